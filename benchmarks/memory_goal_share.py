"""Which steps the teacher's demonstrations show: the share whose goal's object is in view, only in the memory
(``Demonstration.from_memory``: seen before, not in view), or none (exploring), in the chunks a recipe draws.

Composes ``configs/pretrain_agent.yaml`` with the given overrides, draws ``--chunks`` chunks of teacher rows as
pretraining does (``data.draw_chunk``, no DAgger: the agent's own episodes depend on the agent), unrendered, and
counts. With ``pretrain.memory_goal_repeat=R`` the memory-only rows are counted as drawn, R times each.

    python benchmarks/memory_goal_share.py [--chunks 4] [pretrain=sighting pretrain.memory_goal_repeat=4 ...]

Headline (last line): ``memory_only_share: VALUE``, the share of rows whose goal only the memory shows.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from hydra import compose, initialize_config_dir

from memctrl.agent import data
from memctrl.envs.babyai import SUBSETS, BabyAIEBEnv

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--chunks", type=int, default=4, help="chunks drawn (pretrain.steps_per_chunk batches each)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("overrides", nargs="*", help="Hydra overrides of pretrain_agent.yaml (default: pretrain=sighting)")
    args = parser.parse_args()
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        cfg = compose(config_name="pretrain_agent", overrides=args.overrides or ["pretrain=sighting"]).pretrain
    envs = {subset: BabyAIEBEnv(subset, split="train", render=False) for subset in SUBSETS}
    rows = [row for chunk in range(args.chunks) for batch in data.draw_chunk(cfg, envs, args.seed, chunk) for row in batch]
    memory = sum(row.from_memory for row in rows)
    in_view = sum(row.seen == row.observation["env_step"] for row in rows)
    print(f"recipe: memory_policies={list(cfg.memory_policies)} horizons={list(cfg.horizons)} "
          f"memory_goal_repeat={cfg.memory_goal_repeat}; {len(rows)} rows from {args.chunks} chunks")  # fmt: skip
    print(f"in_view_share: {in_view / len(rows):.3f}")
    print(f"explore_share: {(len(rows) - memory - in_view) / len(rows):.3f}")
    print(f"memory_only_share: {memory / len(rows):.3f}")


if __name__ == "__main__":
    main()
