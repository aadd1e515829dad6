"""What playing DAgger's episodes in lockstep saves: the time to draw one chunk of demonstrations with the agent
playing ``dagger_share`` of the episodes, one episode at a time (``dagger_batch=1``) against ``--batch`` of them
together (one batched agent call a step), one torch thread, the same episodes and random streams.

    python benchmarks/dagger_lockstep.py [--agent memctrl/agent/shipped] [--batch 8] [--steps 25] [--share 0.5]

Headline (last line): ``dagger_lockstep_speedup: VALUE``, seconds per chunk one at a time over in lockstep.
"""

from __future__ import annotations

import argparse
import time
from collections import Counter
from pathlib import Path

import torch
from omegaconf import OmegaConf

from memctrl.agent import data
from memctrl.agent.shipped import backbone_options, shipped_agent
from memctrl.agent.teacher import backbone_actor
from memctrl.backbones.hf import HFBackbone

DEFAULT = Path(__file__).resolve().parents[1] / "configs" / "pretrain" / "default.yaml"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agent", default=None, help="a trained agent's directory (default: the shipped agent)")
    parser.add_argument("--batch", type=int, default=8, help="episodes played together (pretrain.dagger_batch)")
    parser.add_argument("--steps", type=int, default=25, help="training steps a chunk holds (steps_per_chunk)")
    parser.add_argument("--share", type=float, default=0.5, help="share of episodes the agent plays")
    args = parser.parse_args()
    torch.set_num_threads(1)
    agent = Path(args.agent) if args.agent else shipped_agent()
    options = backbone_options(agent)
    actor = backbone_actor(HFBackbone(str(agent), **options))
    cfg = OmegaConf.merge(OmegaConf.load(DEFAULT), {"steps_per_chunk": args.steps, "dagger_share": args.share,
                                                    "image_size": options["image_size"]})  # fmt: skip
    envs = data.train_envs(cfg.image_size)
    seconds, labels = {}, {}
    for batch in (1, args.batch, 1, args.batch):  # twice each, interleaved: a busy machine slows both alike
        cfg.dagger_batch = batch
        start = time.perf_counter()
        chunk = data.draw_chunk(cfg, envs, 0, 0, actor)
        seconds.setdefault(batch, []).append(time.perf_counter() - start)
        labels[batch] = [(row.observation["description"], row.action) for rows in chunk for row in rows]
    one, many = min(seconds[1]), min(seconds[args.batch])
    same = sum((Counter(labels[1]) & Counter(labels[args.batch])).values()) / len(labels[1])
    rows = cfg.steps_per_chunk * cfg.batch_size
    print(f"agent {agent}, share {args.share}, {rows} rows a chunk: {one:.1f} s one episode at a time, "
          f"{many:.1f} s {args.batch} in lockstep (best of 2); rows (view, label) in both: {same:.0%} (greedy ties"
          f" may break otherwise in a padded batch)")  # fmt: skip
    print(f"dagger_lockstep_speedup: {one / many:.2f}")


if __name__ == "__main__":
    main()
