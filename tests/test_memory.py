from __future__ import annotations

import pytest

from memctrl.memory import MemoryBank, MemoryEntry, play_memory_step, update_memory
from tests.fakes import CountingEnv


def _entry(step: int) -> MemoryEntry:
    return MemoryEntry(observation={"env_step": step}, action="turn left", feedback="ok", step=step)


def test_update_rule_keeps_only_when_b_is_one():
    bank = MemoryBank()
    assert update_memory(bank, _entry(0), keep=True) is True
    assert update_memory(bank, _entry(1), keep=False) is False
    update_memory(bank, _entry(2), keep=True)
    assert [e.step for e in bank] == [0, 2]


def test_horizon_hands_the_newest_entries_oldest_first():
    bank = MemoryBank(horizon=2)
    for t in range(5):
        update_memory(bank, _entry(t), keep=True)
    assert [e.step for e in bank.context()] == [3, 4]
    assert len(bank) == 5  # C keeps everything kept; only the context is cut


def test_unlimited_horizon_hands_everything():
    bank = MemoryBank(horizon=None)
    for t in range(40):
        update_memory(bank, _entry(t), keep=True)
    assert len(bank.context()) == 40


@pytest.mark.parametrize("horizon", [0, -3])
def test_bad_horizon_is_rejected(horizon):
    with pytest.raises(ValueError, match="positive int or None"):
        MemoryBank(horizon=horizon)


def test_a_memory_step_tells_the_env_the_context_then_keeps_by_b():
    """``play_memory_step``: the env is told the context window the agent acted on (the newest ``horizon`` kept
    entries), the entry carries the env's answer, and b decides whether it joins C."""
    env, bank = CountingEnv(), MemoryBank(horizon=1)
    observation = env.reset(episode_index=2)  # 5 steps
    for keep in (True, False, True):
        observation, _, done, _, kept = play_memory_step(env, bank, observation, "turn left", keep)
        assert kept is keep and not done
    assert [o["env_step"] for o in env.contexts[-1]] == [0]  # the window at step 2 held step 0's entry
    assert [(e.step, e.feedback, e.success) for e in bank] == [(0, "Last action executed successfully.", True),
                                                             (2, "Last action executed successfully.", True)]  # fmt: skip
    play_memory_step(env, bank, observation, "fly", True, memory_rule=False)
    assert env.contexts[-1] is None and bank.entries[-1].success is False


def test_a_keep_gate_decides_after_the_step_from_its_entry_and_the_context():
    env, bank, seen = CountingEnv(), MemoryBank(), []

    def gate(entry: MemoryEntry, context: list[MemoryEntry]) -> bool:
        seen.append((entry.step, entry.success, len(context)))
        return entry.success

    observation = env.reset(episode_index=2)
    for action in ("turn left", "fly", "turn right"):
        observation = play_memory_step(env, bank, observation, action, gate).observation
    assert seen == [(0, True, 0), (1, False, 1), (2, True, 1)]
    assert [e.action for e in bank] == ["turn left", "turn right"]
