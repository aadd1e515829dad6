"""The expert contract, and the plan-following loop the MLLM experts (``openai``, ``hf``) share.

An expert drives an embodied env to collect the offline labels of μ_Expert: ``reset(env)`` at the start of an
episode, ``act(env) -> str`` for the next action name (from ``env.language_skill_set``), ``update(info)`` with
the env's answer. The labels are made elsewhere, the paper's way, and embedded by the *student* backbone.

The MLLM experts plan the way EmbodiedBench's evaluator does, because that is how GPT-4o earned the success rates
the paper relies on (56.3% EB-ALFRED, 59.0% EB-Habitat): one planner call yields a plan, executed open-loop one
action per ``act``; the expert replans when the plan runs out or an action fails. Unlike EmbodiedBench it also
writes invalid plans into the history it prompts with, so a rerun of an unreadable answer is a new prompt (with a
cached, temperature-0 answer the same prompt would only repeat the same mistake).

An expert that never fails gives almost no negatives under the paper's label rule, so ``FallibleExpert`` wraps any
expert and takes a uniformly random skill instead with probability ``p_random``.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np

from memctrl.backbones.decoding import decode_plan
from memctrl.memory import MemoryEntry

# What act() returns when the response held no executable action: not a name in any action list, so the env
# counts it as an invalid action (EBAlfredAdapter / EBHabitatAdapter: no env step, one of the 10 invalid).
INVALID_ACTION = ""


@runtime_checkable
class Expert(Protocol):
    """An expert policy over an embodied env (``BabyAIEBEnv`` or an EmbodiedBench adapter)."""

    def reset(self, env: Any) -> None:
        """Start an episode of ``env`` (call after ``env.reset``)."""
        ...

    last_response: str  # the raw response behind the last act ("" for an expert that writes none)

    def act(self, env: Any) -> str:
        """The next action name, from ``env.language_skill_set``; ``""`` when there is none to give."""
        ...

    def update(self, info: dict[str, Any]) -> None:
        """The ``info`` that ``env.step`` returned for the last ``act``."""
        ...


class PlanningExpert:
    """EmbodiedBench's plan-then-execute loop over a planner that returns EmbodiedBench JSON text.

    Subclasses implement ``respond``. ``history`` is the episode so far as memory entries (the expert keeps
    every step, as EmbodiedBench's planner does). Counters: ``planner_calls`` and ``plan_errors`` (responses
    that gave no executable action) over the expert's lifetime.
    """

    def __init__(self) -> None:
        self.history: list[MemoryEntry] = []
        self.planner_calls = 0
        self.plan_errors = 0
        self._plan: deque[str] = deque()
        self._pending: tuple[dict[str, Any], str] | None = None
        # The planner call behind the current plan: what an EmbodiedBench env reads to tell an empty plan
        # (the episode ends) from an unreadable answer.
        self.last_response = ""

    def respond(
        self,
        observation: dict[str, Any],
        instruction: str,
        history: Sequence[MemoryEntry],
        action_names: Sequence[str],
    ) -> str:
        """The planner's raw response (EmbodiedBench JSON) to the current observation."""
        raise NotImplementedError

    def reset(self, env: Any) -> None:
        self.history = []
        self._plan.clear()
        self._pending = None

    def act(self, env: Any) -> str:
        names = list(env.language_skill_set)
        if not self._plan:
            text = self.respond(env.last_observation, env.episode_language_instruction, self.history, names)
            self.last_response = text
            self.planner_calls += 1
            self._plan.extend(decode_plan(text, names))
            if not self._plan:
                self.plan_errors += 1
        action = self._plan.popleft() if self._plan else INVALID_ACTION
        self._pending = (env.last_observation, action)
        return action

    def update(self, info: dict[str, Any]) -> None:
        if self._pending is None:
            raise RuntimeError("update() was called without a preceding act()")
        observation, action = self._pending
        self._pending = None
        success = bool(info["last_action_success"])
        self.history.append(
            MemoryEntry(
                observation=observation,
                action=action,
                feedback=info["env_feedback"],
                step=int(observation.get("env_step", 0)),
                success=success,
            )
        )
        if not success:  # EmbodiedBench's evaluator: replan after the first failed action
            self._plan.clear()


class FallibleExpert:
    """An expert that, with probability ``p_random`` per step, takes a uniformly random skill instead.

    Args:
        expert: anything with ``reset(env)``, ``act(env) -> str`` and ``update(info)``.

    Keyword Args:
        p_random: chance of a random skill per step.
        seed: seeds the failures.
    """

    def __init__(self, expert: Any, *, p_random: float = 0.0, seed: int = 0) -> None:
        if not 0.0 <= p_random <= 1.0:
            raise ValueError(f"p_random must lie in [0, 1], got {p_random}")
        self.expert = expert
        self.p_random = p_random
        self.last_response = ""
        self._rng = np.random.default_rng(seed)

    def reset(self, env: Any) -> None:
        self.expert.reset(env)

    def act(self, env: Any) -> str:
        action = self.expert.act(env)  # always asked, so the expert's own state stays in step with the env
        self.last_response = self.expert.last_response
        if self._rng.random() < self.p_random:
            skills = list(env.language_skill_set)
            self.last_response = ""  # a replaced action has no response behind it
            return skills[int(self._rng.integers(len(skills)))]
        return action

    def update(self, info: dict[str, Any]) -> None:
        self.expert.update(info)
