"""Do a run's embeddings carry its expert labels? μ trained as the offline stage trains it, scored on held-out episodes.

The offline stage reports BCE on the batches it trains on. This probe splits a run's expert buffer by episode
(every ``--holdout``-th episode held out), trains ``MemoryHead`` with ``MemoryBCELoss`` on class-balanced batches
of the rest (the offline stage's steps, batch size and lr from the run's ``config.yaml``) and prints, per label
rule, the held-out balanced accuracy and the ROC AUC of μ's keep probability. 0.5 is chance: the embedding then
holds nothing μ can read the label from.

    python benchmarks/head_probe.py --run D [--run D2 ...] [--holdout 5] [--seed 0]

Headline (last line): ``probe_auc_<rule>: VALUE`` for the first run's first label rule.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from omegaconf import OmegaConf
from tensordict import TensorDict

from losses import MemoryBCELoss
from memctrl.heads import MemoryHead, make_memory_actor


def auc(scores: torch.Tensor, labels: torch.Tensor) -> float:
    """ROC AUC: the chance that a random positive scores above a random negative (ties count half)."""
    pos, neg = scores[labels == 1], scores[labels == 0]
    if not len(pos) or not len(neg):
        return float("nan")
    greater = (pos[:, None] > neg[None]).float().mean()
    ties = (pos[:, None] == neg[None]).float().mean()
    return float(greater + 0.5 * ties)


def probe(run: Path, rule: str, holdout: int, seed: int) -> dict[str, float]:
    cfg = OmegaConf.load(run / "config.yaml")
    data = TensorDict.load_memmap(run / "expert" / "buffer").to_tensordict()
    embedding, label = data[f"embedding_{rule}"].float(), data[f"label_{rule}"].float()
    held = (data["episode_id"].squeeze(-1) % holdout) == 0
    train_rows = [torch.nonzero(~held & (label.squeeze(-1) == c)).squeeze(-1) for c in (0, 1)]
    generator = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    head = MemoryHead(embedding.shape[-1], hidden_dim=cfg.offline.hidden_dim)
    loss_module = MemoryBCELoss(make_memory_actor(head), class_weight="none")
    optimizer = torch.optim.Adam(loss_module.parameters(), lr=cfg.offline.lr)
    half = cfg.offline.batch_size // 2
    for _ in range(cfg.offline.steps):  # class-balanced batches, as the offline stage's sampler draws them
        rows = torch.cat([r[torch.randint(len(r), (half,), generator=generator)] for r in train_rows])
        out = loss_module(TensorDict(embedding=embedding[rows], label=label[rows], batch_size=[len(rows)]))
        optimizer.zero_grad()
        out["loss_bce"].backward()
        optimizer.step()
    with torch.no_grad():
        p = torch.sigmoid(head(embedding[held])).squeeze(-1)
    y = label[held].squeeze(-1)
    keep = p > 0.5
    balanced = 0.5 * (keep[y == 1].float().mean() + (~keep[y == 0]).float().mean())
    return {"held_out_samples": int(held.sum()), "positive_fraction": float(y.mean()),
            "balanced_accuracy": float(balanced), "auc": auc(p, y)}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, action="append", required=True, help="a run directory (repeatable)")
    parser.add_argument("--rules", nargs="+", default=["hindsight", "paper"], help="label rules to probe")
    parser.add_argument("--holdout", type=int, default=5, help="hold out every k-th episode")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    headline = None
    for run in args.run:
        for rule in args.rules:
            result = probe(run, rule, args.holdout, args.seed)
            print(json.dumps({"run": str(run), "rule": rule, **{k: round(v, 4) for k, v in result.items()}}))
            headline = headline or f"probe_auc_{rule}: {result['auc']:.3f}"
    print(headline)


if __name__ == "__main__":
    main()
