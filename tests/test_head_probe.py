"""benchmarks/head_probe.py on expert buffers whose embeddings carry the label, or do not."""

from __future__ import annotations

import sys
from pathlib import Path

import torch
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from head_probe import auc, probe  # noqa: E402


def fake_run(directory: Path, *, informative: bool) -> Path:
    """A run directory with an offline block and an expert buffer of 60 episodes x 10 steps."""
    generator = torch.Generator().manual_seed(0)
    n = 600
    label = (torch.rand(n, 1, generator=generator) < 0.4).float()
    embedding = torch.randn(n, 8, generator=generator)
    if informative:
        embedding[:, 0] += 3.0 * (2 * label[:, 0] - 1)
    TensorDict(
        embedding_hindsight=embedding, label_hindsight=label,
        episode_id=torch.arange(n).div(10, rounding_mode="floor")[:, None], batch_size=[n],
    ).memmap_(directory / "expert" / "buffer")  # fmt: skip
    (directory / "config.yaml").write_text("offline: {steps: 150, batch_size: 64, lr: 1.0e-2, hidden_dim: 16}\n")
    return directory


def test_auc_orders_positives_above_negatives_and_counts_ties_half():
    labels = torch.tensor([1, 1, 0, 0])
    assert auc(torch.tensor([0.9, 0.8, 0.2, 0.1]), labels) == 1.0
    assert auc(torch.tensor([0.1, 0.2, 0.8, 0.9]), labels) == 0.0
    assert auc(torch.full((4,), 0.5), labels) == 0.5


def test_the_probe_reads_a_label_the_embedding_holds_and_not_one_it_lacks(tmp_path):
    held = probe(fake_run(tmp_path / "informative", informative=True), "hindsight", holdout=5, seed=0)
    blind = probe(fake_run(tmp_path / "blind", informative=False), "hindsight", holdout=5, seed=0)
    assert held["held_out_samples"] == blind["held_out_samples"] == 120  # every 5th of 60 episodes
    assert held["auc"] > 0.95 and held["balanced_accuracy"] > 0.9
    assert 0.3 < blind["auc"] < 0.7 and 0.3 < blind["balanced_accuracy"] < 0.7
