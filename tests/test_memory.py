from __future__ import annotations

import pytest

from memctrl.memory import MemoryBank, MemoryEntry, update_memory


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
