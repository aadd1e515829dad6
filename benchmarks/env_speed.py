"""BabyAI-EB throughput: skill steps per second on one core, with and without rendering ``head_rgb``.

The policy mixes the oracle expert's skills (valid, BFS navigation: the expensive kind) with uniformly random
ones (often invalid: the cheap kind), half and half, over every subset. Only the env is timed (``step`` and the
episode ``reset`` s, world generation included), not the policy.
The headline (printed last) is the no-render figure that the CPU planner pipeline runs at.

    python benchmarks/env_speed.py [--steps 3000]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from memctrl.envs.babyai import SUBSETS, BabyAIEBEnv, OracleExpert


def skill_steps_per_s(render: bool, steps: int, seed: int = 0) -> float:
    """Skill steps per second over ``steps`` steps spread evenly over the subsets' train episodes."""
    rng, expert = np.random.default_rng(seed), OracleExpert()
    per_subset, elapsed = steps // len(SUBSETS), 0.0
    for subset in SUBSETS:
        env, done = BabyAIEBEnv(subset, split="train", render=render), True
        for _ in range(per_subset):
            start = time.perf_counter()
            if done:
                env.reset()
                done = False
            elapsed += time.perf_counter() - start
            action = expert.act(env) if rng.random() < 0.5 else int(rng.integers(len(env.language_skill_set)))
            start = time.perf_counter()
            _, _, done, _ = env.step(action)
            elapsed += time.perf_counter() - start
    return per_subset * len(SUBSETS) / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000, help="skill steps per measurement")
    args = parser.parse_args()
    print(f"skill_steps_per_s_render: {skill_steps_per_s(True, args.steps):.0f}")
    print(f"skill_steps_per_s_no_render: {skill_steps_per_s(False, args.steps):.0f}")


if __name__ == "__main__":
    main()
