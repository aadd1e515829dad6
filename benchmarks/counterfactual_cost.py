"""What a counterfactual label costs: env steps, agent calls and CPU time per branched episode, four ways.

    python benchmarks/counterfactual_cost.py                      # 4 train episodes per subset, random gate at 0.4
    python benchmarks/counterfactual_cost.py --episodes 10 --rate 0.3

Every way branches every keep decision of the same factual episodes (the default config's planner, horizon and
reward) and gives the same Δ for each (checked here, as in ``tests/test_counterfactual.py``):

- ``snapshot``: deepcopy the env before every step; a branch plays on from the copy;
- ``replay``: reset and replay the shared prefix with the agent's outputs cached (the agent is called on the
  suffix only, so a real MLLM costs as much as with snapshots, but the simulator steps through the prefix again);
- ``+rejoin``: either, stopping a branch once it has rejoined the factual run (the same actions and validity
  since the flip and the same context window: from there on both runs are identical).

``replay+rejoin`` is what a simulator that cannot be copied (AI2-THOR, Habitat) would run; its env steps per
branched episode, over the factual episode's, is the headline (last line):
``counterfactual_replay_rejoin_env_steps_over_factual: VALUE``. Each row prints, per branched episode (the
factual one and all its branches): env steps, agent calls, and both as a multiple of the factual episode's.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from collectors.counterfactual import CounterfactualCollector, random_behaviour
from memctrl.factories import make_backbone, make_embodied_env

CONFIG_DIR = str(Path(__file__).resolve().parents[1] / "configs")
WAYS = (("snapshot", False), ("snapshot", True), ("replay", False), ("replay", True))


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--episodes", type=int, default=4, help="train episodes per subset")
    parser.add_argument(
        "--rate", type=float, default=0.4, help="the random behaviour gate's keep probability"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        cfg = compose(config_name="default")
    reward = {key: float(cfg.reward[key]) for key in ("success_weight", "valid_weight", "valid_offset")}
    gate = random_behaviour(args.rate)
    totals, deltas, factual_steps, factual_calls, episodes = {}, {}, 0, 0, 0
    for i, subset in enumerate(cfg.subsets):
        for branch, rejoin in WAYS:
            env = make_embodied_env(cfg.env, eval_set=subset, split="train")
            collector = CounterfactualCollector(env, make_backbone(cfg.backbone), horizon=cfg.memory.horizon,
                                                memory_rule=cfg.env.memory_rule, reward=reward, branch=branch,
                                                stop_on_rejoin=rejoin, seed=i)  # fmt: skip
            start, found = time.perf_counter(), []
            for index in range(args.episodes):
                episode = collector.play(index, gate)
                found += collector.deltas(episode, gate)
                if (branch, rejoin) == WAYS[0]:
                    factual_steps += episode.env_steps
                    factual_calls += episode.agent_calls
                    episodes += 1
            seconds = time.perf_counter() - start
            way = f"{branch}{'+rejoin' if rejoin else ''}"
            steps, calls, before = collector.env_steps, collector.agent_calls, totals.get(way, (0, 0, 0.0))
            totals[way] = (before[0] + steps, before[1] + calls, before[2] + seconds)
            deltas.setdefault(way, []).extend(found)
    agree = all(d == deltas["snapshot"] for d in deltas.values())
    nonzero = sum(d != 0 for d in deltas["snapshot"]) / len(deltas["snapshot"])
    print(f"{episodes} factual episodes ({args.episodes} per subset), random gate at {args.rate}: "
          f"{factual_steps / episodes:.1f} env steps and agent calls each, {len(deltas['snapshot'])} decisions, "
          f"{100 * nonzero:.1f}% with Δ ≠ 0; every way gives the same Δ: {agree}")  # fmt: skip
    print(
        f"{'way':16s} {'env steps':>10s} {'x factual':>10s} {'agent calls':>12s} {'x factual':>10s} {'ms':>8s}"
    )
    for way, (steps, calls, seconds) in totals.items():
        print(f"{way:16s} {steps / episodes:10.1f} {steps / factual_steps:10.1f} {calls / episodes:12.1f} "
              f"{calls / factual_calls:10.1f} {1000 * seconds / episodes:8.1f}")  # fmt: skip
    if not agree:
        raise SystemExit("the four ways disagree on some Δ: a branch is not reproducing its episode")
    print(
        f"counterfactual_replay_rejoin_env_steps_over_factual: {totals['replay+rejoin'][0] / factual_steps:.2f}"
    )


if __name__ == "__main__":
    main()
