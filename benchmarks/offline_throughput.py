"""Offline training throughput: BCE samples per second drawn from the expert buffer on its memmap storage
(``ExpertBuffer.load(..., in_memory=False)``) against its RAM copy (``in_memory=True``, what ``run_offline``
uses), and the wall time of the offline stage itself.

The buffer is collected first, into a temporary directory, with ``memctrl.pipeline.run_expert`` and the default
expert settings (``expert.episodes_per_subset`` episodes of each subset, the oracle with ``expert.p_random``
failures; ``--episodes-per-subset`` collects a smaller one). For each storage, ``sample()`` (class-balanced
``PrioritizedSampler`` draws of ``offline.batch_size``) is timed alone, and inside a full BCE step (sample,
``MemoryBCELoss``, backward, Adam). The memmap files have just been written, so they sit in the page cache:
these are hot-cache figures (a buffer read cold from disk, or one larger than RAM, samples slower).
``offline_train_seconds`` is the wall time of ``run_offline`` with the default ``offline.steps`` and
``offline.batch_size`` and one head (``expert.labels=[paper]``): loading the buffer into RAM, balancing
it, the steps, its checkpoints and saving the head. Every figure is a median over ``--repeats``, measured
round-robin (the cores are shared).

    python benchmarks/offline_throughput.py [--repeats 5] [--steps 200] [--episodes-per-subset N]

Headline (last line): ``offline_train_seconds: VALUE``.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig

from collectors.expert import ExpertBuffer
from losses import MemoryBCELoss
from memctrl.factories import make_backbone
from memctrl.heads import MemoryHead, make_memory_actor
from memctrl.pipeline import run_expert, run_offline
from memctrl.rundir import RunDir
from memctrl.stages import offline_heads

CONFIG_DIR = str(Path(__file__).resolve().parents[1] / "configs")


def load_config(overrides: list[str]) -> DictConfig:
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        return compose(config_name="default", overrides=overrides)


def samples_per_s(cfg: DictConfig, directory: Path, *, in_memory: bool, steps: int, train: bool) -> float:
    """Samples per second over ``steps`` draws of ``offline.batch_size`` (plus a BCE step if ``train``)."""
    label_key = f"label_{cfg.expert.labels[0]}"  # the one label rule the benchmark trains (expert.labels=[paper])
    buffer = ExpertBuffer.load(directory, batch_size=cfg.offline.batch_size, label_key=label_key,
                               seed=cfg.seed, in_memory=in_memory)  # fmt: skip
    buffer.balance()
    loss_module = MemoryBCELoss(make_memory_actor(MemoryHead(buffer.storage[0]["embedding_paper"].shape[-1],
                                                             hidden_dim=cfg.offline.hidden_dim)))  # fmt: skip
    optimizer = torch.optim.Adam(loss_module.parameters(), lr=cfg.offline.lr)
    buffer.sample()  # warm-up
    start = time.perf_counter()
    for _ in range(steps):
        batch = buffer.sample()
        if train:
            loss = loss_module(batch)["loss_bce"]
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    return steps * cfg.offline.batch_size / (time.perf_counter() - start)


def offline_stage_seconds(cfg: DictConfig, expert_dir: Path, backbone: object, scratch: Path) -> float:
    """Wall seconds of ``run_offline`` in a fresh output directory (no checkpoint to resume from)."""
    output_dir = Path(tempfile.mkdtemp(dir=scratch))
    (output_dir / "expert").symlink_to(expert_dir, target_is_directory=True)
    start = time.perf_counter()
    run_offline(cfg, backbone, RunDir(output_dir), None, offline_heads(cfg))
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--steps", type=int, default=200, help="draws per throughput measurement")
    parser.add_argument(
        "--episodes-per-subset", type=int, default=None, help="default: expert.episodes_per_subset"
    )
    args = parser.parse_args()
    overrides = ["progress=false", "expert.labels=[paper]", "online.init=head_paper", "eval.methods=[none]"]
    if args.episodes_per_subset is not None:
        overrides.append(f"expert.episodes_per_subset={args.episodes_per_subset}")
    cfg = load_config(overrides)
    torch.set_num_threads(cfg.torch_threads)  # as memctrl.train does
    median = statistics.median
    backbone = make_backbone(cfg.backbone)
    with tempfile.TemporaryDirectory() as scratch:
        scratch = Path(scratch)
        start = time.perf_counter()
        buffer = run_expert(cfg, backbone, RunDir(scratch), None)  # writes <scratch>/expert
        print(f"expert buffer: {len(buffer)} samples from {cfg.expert.episodes_per_subset} episodes x "
              f"{len(cfg.subsets)} subsets (p_random={cfg.expert.p_random}), collected in "
              f"{time.perf_counter() - start:.1f} s")  # fmt: skip
        expert_dir = scratch / "expert"
        rates: dict[str, list[float]] = {}
        train_s = []
        for _ in range(args.repeats):
            for in_memory in (False, True):
                for train in (False, True):
                    key = f"{'ram' if in_memory else 'memmap'}_{'bce_step' if train else 'sample'}"
                    rate = samples_per_s(cfg, expert_dir, in_memory=in_memory, steps=args.steps, train=train)
                    rates.setdefault(key, []).append(rate)
            train_s.append(offline_stage_seconds(cfg, expert_dir, backbone, scratch))
    for key, values in rates.items():
        print(
            f"{key}_samples_per_s: {median(values):.0f}  (repeats: {', '.join(f'{v:.0f}' for v in values)})"
        )
    for kind in ("sample", "bce_step"):
        ratio = median(rates[f"ram_{kind}"]) / median(rates[f"memmap_{kind}"])
        print(f"ram_over_memmap_{kind}: {ratio:.2f}")
    print(
        f"offline stage: {cfg.offline.steps} steps x {cfg.offline.batch_size} samples, one head; "
        f"repeats: {', '.join(f'{s:.2f}' for s in train_s)} s"
    )
    print(f"offline_train_seconds: {median(train_s):.2f}")


if __name__ == "__main__":
    main()
