"""The rule gates and controls that do not learn: what each keeps, on hand-made inputs and in MemoryControlEnv."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from memctrl.envs.babyai import BabyAIEBEnv
from memctrl.envs.babyai.planner import PlannerBackbone
from memctrl.envs.memory_env import MemoryControlEnv
from memctrl.gates import keep_rule, make_gate, rate_after_first
from memctrl.memory import MemoryEntry


def _obs(*names: str) -> dict:
    return {"objects": [{"name": n} for n in names]}


def _entry(*names: str) -> MemoryEntry:
    return MemoryEntry(observation=_obs(*names), action="turn left", feedback="", step=0)


def test_keep_rule_keeps_the_start_new_objects_and_unseen_changes_only():
    context = [_entry("red ball", "grey door")]
    babyai = {"first": False, "unseen_effect": BabyAIEBEnv.unseen_effect}
    assert keep_rule(_obs(), [], "turn left", first=True)  # the first step
    assert keep_rule(_obs("red ball", "blue key"), context, "turn left", **babyai)  # the key is new
    assert not keep_rule(_obs("red ball"), context, "turn left", **babyai)  # nothing new
    assert keep_rule(_obs("red ball"), context, "go through the grey door", **babyai)  # later views won't show it
    assert keep_rule(_obs(), context, "put down the object in hand", **babyai)
    assert not keep_rule(_obs(), context, "pick up the red ball", **babyai)
    # The core holds no env's skills: without the env's unseen_effect, no action counts as unseen.
    assert not keep_rule(_obs(), context, "put down the object in hand", first=False)


def test_random_first_always_keeps_the_first_step_and_otherwise_keeps_at_its_rate():
    gate = make_gate("random_first", keep_rate=0.25, seed=0)
    first = torch.zeros(4000, 1)
    first[::10] = 1.0
    td = gate(TensorDict(first_step=first, batch_size=[4000]))
    assert td["action"][first > 0].eq(1.0).all()
    assert td["action"][first == 0].mean().item() == pytest.approx(0.25, abs=0.03)


def test_rate_after_first_keeps_the_expected_keep_fraction():
    for rate, steps in ((0.4, 12.0), (0.1, 20.0), (0.9, 3.0)):
        q = rate_after_first(rate, steps)
        assert (1 + q * (steps - 1)) / steps == pytest.approx(rate)
    assert rate_after_first(0.05, 10.0) == 0.0  # the first step alone keeps more than the rate
    assert rate_after_first(0.5, 1.0) == 0.5


def test_the_env_exposes_the_rule_and_the_first_step_to_the_gates():
    env = MemoryControlEnv([BabyAIEBEnv("base", render=False) for _ in range(2)], PlannerBackbone(), horizon=4,
                           episodes="sequential")  # fmt: skip
    td = env.reset()
    assert td["first_step"].eq(1.0).all() and td["rule_keep"].eq(1.0).all()  # the start is always kept
    td = make_gate("rule")(td)
    nxt = env.step(td)["next"]
    assert nxt["first_step"].eq(0.0).all()
    for k in range(2):  # the env's rule_keep is keep_rule on the bank it now holds
        bank = env.banks[k]
        action = env._responses[k]
        expected = keep_rule(env._observations[k], bank.context(), action_name(env, k, action), first=False)
        assert nxt["rule_keep"][k].item() == float(expected)


def action_name(env: MemoryControlEnv, k: int, response: str) -> str:
    from memctrl.backbones.decoding import decode_plan

    plan = decode_plan(response, list(env.envs[k].language_skill_set))
    return plan[0] if plan else ""
