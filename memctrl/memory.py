"""The memory bank C of the paper, its update rule, and one memory-controlled step.

An entry is one past step: the observation O_c the agent saw, the action a it took there, the env's feedback to
that action and the backbone's embedding of O_c. The agent is handed at most ``horizon`` entries (the paper's
token horizon h): the newest ones, oldest dropped first.

``play_memory_step`` is the one place a step with memory is played (the env executes a, told what the context
holds; the keep decision b updates C): ``MemoryControlEnv`` and the counterfactual and teacher collectors call
it, and the expert collector, which replays its episodes without the env, builds its entries with
``memory_entry`` and keeps them with ``update_memory``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple, TypeVar

import torch

T = TypeVar("T")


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
        return cut_to_horizon(self.entries, self.horizon)

    def clear(self) -> None:
        self.entries.clear()


def cut_to_horizon(items: Sequence[T], horizon: int | None) -> list[T]:
    """The newest ``horizon`` of ``items`` (all of them when ``horizon`` is ``None``), oldest first: the window
    ``MemoryBank.context`` hands the agent, for ``items`` kept in step with the bank's entries."""
    return list(items) if horizon is None else list(items[-horizon:])


def memory_entry(
    observation: dict[str, Any], action: str, info: dict[str, Any], *, embedding: torch.Tensor | None = None
) -> MemoryEntry:
    """The entry ``(O_c, a)`` of a step: ``observation`` seen, ``action`` executed, ``info`` the env's answer."""
    return MemoryEntry(
        observation=observation,
        action=action,
        feedback=info["env_feedback"],
        step=int(observation.get("env_step", 0)),
        embedding=embedding,
        success=bool(info["last_action_success"]),
    )


def update_memory(bank: MemoryBank, entry: MemoryEntry, keep: bool) -> bool:
    """The paper's update rule: ``C' = C ∪ {(O_c, a)}`` if ``b = 1``, else ``C' = C``. Returns ``keep``."""
    if keep:
        bank.entries.append(entry)
    return keep


# b from the step's entry and the context the agent had: for a gate that decides after seeing a's outcome.
KeepGate = Callable[[MemoryEntry, list[MemoryEntry]], bool]


class MemoryStep(NamedTuple):
    """What ``play_memory_step`` played: the env's ``step`` output and whether the entry was kept."""

    observation: dict[str, Any]
    reward: float
    done: bool
    info: dict[str, Any]
    kept: bool


def play_memory_step(
    env: Any,
    bank: MemoryBank,
    observation: dict[str, Any],
    action: str,
    keep: bool | KeepGate,
    *,
    reasoning: str = "",
    memory_rule: bool = True,
    embedding: torch.Tensor | None = None,
) -> MemoryStep:
    """One memory-controlled step: the env executes ``action``, then ``update_memory`` applies b to ``(O_c, a)``.

    Args:
        env: the embodied env (``step(action, reasoning=, context=)`` as ``BabyAIEBEnv`` and the EB adapters).
        bank: the memory C; its context (the newest ``horizon`` entries) is what the agent acted on.
        observation: O_c, the observation the agent acted on.
        action: a, the action name executed.
        keep: b, or a gate deciding b from the step's entry and the context (called once, after the env step).

    Keyword Args:
        reasoning: the agent's raw response (EmbodiedBench adapters end the episode on an empty plan).
        memory_rule: tell the env what the context holds (BabyAI-EB's memory rule); ``False`` tells it nothing.
        embedding: the ``(D,)`` embedding of O_c stored with the entry.
    """
    context = bank.context()
    next_observation, reward, done, info = env.step(
        action, reasoning=reasoning, context=[entry.observation for entry in context] if memory_rule else None
    )
    entry = memory_entry(observation, action, info, embedding=embedding)
    kept = update_memory(bank, entry, keep(entry, context) if callable(keep) else keep)
    return MemoryStep(next_observation, reward, done, info, kept)
