"""The memory bank C of the paper and its update rule.

An entry is one past step: the observation O_c the agent saw, the action a it took there, the env's feedback to
that action and the backbone's embedding of O_c. The agent is handed at most ``horizon`` entries (the paper's
token horizon h): the newest ones, oldest dropped first.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import torch


@dataclass
class MemoryEntry:
    """One remembered step ``(O_c, a)`` plus what the env said about ``a``.

    Attributes:
        observation: the observation dict the agent saw (``head_rgb``, ``description``, ``objects``, ...).
        action: the action name the agent executed there.
        feedback: the env's ``env_feedback`` for that action.
        embedding: the backbone's embedding of the observation, ``(D,)``; ``None`` when not computed.
        step: the env step at which the observation was seen (0 is the first observation of the episode).
        success: whether the action was valid (``last_action_success``).
    """

    observation: dict[str, Any]
    action: str
    feedback: str
    step: int
    embedding: torch.Tensor | None = None
    success: bool = True


@dataclass
class MemoryBank:
    """The memory C: every kept entry, of which the newest ``horizon`` form the context ``c = F(C, I)``.

    Args:
        horizon: the most entries handed to the agent; ``None`` means unlimited.
    """

    horizon: int | None = None
    entries: list[MemoryEntry] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.horizon is not None and self.horizon < 1:
            raise ValueError(f"horizon must be a positive int or None (unlimited), got {self.horizon!r}")

    def __len__(self) -> int:
        return len(self.entries)

    def __iter__(self) -> Iterator[MemoryEntry]:
        return iter(self.entries)

    def context(self) -> list[MemoryEntry]:
        """The entries handed to the agent: the newest ``horizon`` kept ones, oldest first."""
        if self.horizon is None:
            return list(self.entries)
        return self.entries[-self.horizon :]

    def clear(self) -> None:
        self.entries.clear()


def update_memory(bank: MemoryBank, entry: MemoryEntry, keep: bool) -> bool:
    """The paper's update rule: ``C' = C ∪ {(O_c, a)}`` if ``b = 1``, else ``C' = C``. Returns ``keep``."""
    if keep:
        bank.entries.append(entry)
    return keep
