"""How much can choosing what to remember gain on BabyAI-EB with the planner? Hand-written gates, some with oracle
access to the action just taken, played in a bare loop (no torchrl) on the eval split.

The planner acts, the env steps under the memory rule with the context, then the gate decides whether the step
``(O_c, a)`` enters memory, exactly as ``MemoryControlEnv`` orders it. Gates:

- ``complete`` / ``none``: keep everything / nothing;
- ``simple``: the planner's own ``should_keep`` rule (first sightings of what the instruction names, doors, the
  starting view);
- ``simple+changes``: ``simple`` plus every valid step whose effect later views do not show (passing a door,
  putting an object down). It reads the action, so no head that sees only O_c can match it exactly; it is an
  estimate of what selection can gain, and the target the hindsight labels aim at.

    python benchmarks/oracle_gates.py [hydra overrides, e.g. memory.horizon=3 backbone.p_distract=0]

Headline (last line): ``oracle_gate_gain: VALUE``, the average success of ``simple+changes`` minus ``complete``
(points of %).
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig

from memctrl.envs.babyai import BabyAIEBEnv
from memctrl.envs.memory_env import first_action
from memctrl.factories import make_backbone, make_embodied_env
from memctrl.labels import changes_unseen
from memctrl.memory import MemoryBank, MemoryEntry, update_memory

CONFIG_DIR = str(Path(__file__).resolve().parents[1] / "configs")
Gate = Callable[[Any, dict, str, list, str, dict], bool]  # (planner, obs, instruction, context, action, info)


def _changes_unseen(action: str, info: dict) -> bool:
    return changes_unseen({"valid": bool(info["last_action_success"]), "action": action}, BabyAIEBEnv.unseen_effect)


GATES: dict[str, Gate] = {
    "complete": lambda *_: True,
    "none": lambda *_: False,
    "simple": lambda planner, obs, instr, ctx, action, info: planner.should_keep(obs, instr, ctx),
    "simple+changes": lambda planner, obs, instr, ctx, action, info: (
        planner.should_keep(obs, instr, ctx) or _changes_unseen(action, info)
    ),
}


def play(cfg: DictConfig, gate: Gate) -> tuple[dict[str, float], float]:
    """Success per subset over its eval episodes, and the fraction of steps kept."""
    backbone = make_backbone(cfg.backbone)
    success, kept, steps = {}, 0, 0
    for i, subset in enumerate(cfg.subsets):
        backbone.reseed(cfg.seed + i)  # as evaluate_gate: every gate meets the same agent randomness
        env = make_embodied_env(cfg.env, eval_set=subset, split="eval")
        wins = 0
        for index in range(cfg.eval.episodes):
            obs, bank, done = env.reset(episode_index=index), MemoryBank(cfg.memory.horizon), False
            instruction, info = env.episode_language_instruction, {"task_success": 0.0}
            while not done:
                context = bank.context()
                response = backbone.act(obs, instruction, context, env.language_skill_set)
                action = first_action(response, env.language_skill_set)
                next_obs, _, done, info = env.step(action, context=[e.observation for e in context])
                keep = gate(backbone.planner, obs, instruction, context, action, info)
                entry = MemoryEntry(observation=obs, action=action, feedback=info["env_feedback"],
                                    step=int(obs["env_step"]), success=bool(info["last_action_success"]))  # fmt: skip
                update_memory(bank, entry, keep)
                kept, steps, obs = kept + keep, steps + 1, next_obs
            wins += info["task_success"] > 0.5
        success[subset] = wins / cfg.eval.episodes
    return success, kept / max(1, steps)


def main(overrides: list[str]) -> None:
    torch.set_num_threads(1)
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        cfg = compose(config_name="default", overrides=overrides)
    print(f"horizon={cfg.memory.horizon} p_distract={cfg.backbone.p_distract} "
          f"episodes={cfg.eval.episodes} x {len(cfg.subsets)} subsets (eval split)")  # fmt: skip
    average = {}
    for name, gate in GATES.items():
        success, kept = play(cfg, gate)
        average[name] = 100 * sum(success.values()) / len(success)
        per = " ".join(f"{s}={100 * v:.0f}" for s, v in success.items())
        print(f"{name:15s} success={average[name]:5.1f}%  kept={100 * kept:5.1f}%  {per}")
    print(f"oracle_gate_gain: {average['simple+changes'] - average['complete']:.1f}")


if __name__ == "__main__":
    main(sys.argv[1:])
