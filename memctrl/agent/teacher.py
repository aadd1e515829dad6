"""Demonstrations for behaviour cloning: the teacher, and the memory policies that build its contexts.

The teacher is ``ContextPlanner`` with every imperfection off (``p_random_action = p_hallucinate = p_distract =
0``). It acts only on what the agent is shown: the current observation, the instruction and the context the
episode's memory policy built (the planner keeps no state between calls), so each label is a function of the
agent's own input, apart from the planner's coin flips while exploring. The privileged ``OracleExpert`` plays
with the memory rule off and plans on the true map, so its choices cannot be read off the prompt.

Contexts come from a memory policy drawn per episode (:data:`MEMORY_POLICIES`), at a horizon drawn per episode
(``None`` is unlimited); a finite horizon over ``complete`` is a sliding window. The agent thus sees contexts
from no single gate. ``action_noise`` executes a random action instead of the teacher's with that chance while
the label stays the teacher's (DART, Laskey et al. 2017): the demonstrations then cover the recoveries from
mistakes the agent will make. With an ``actor`` (DAgger, Ross et al. 2011) the agent itself chooses every executed
action and the teacher only labels the states the agent reaches, so the agent learns to recover from its own
mistakes rather than from random ones. BabyAI-EB's memory rule is on throughout.
"""

from __future__ import annotations

from collections.abc import Callable, Generator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from memctrl.envs.babyai.planner_policy import EXPLORE, ContextPlanner, PlannerConfig
from memctrl.memory import KeepGate, MemoryBank, MemoryEntry, play_memory_step

# complete: keep every step; none: keep nothing; random: keep each step with a rate drawn per episode;
# rule: keep the first step, any view showing an object the context does not, and every go-through or put-down.
MEMORY_POLICIES = ("complete", "none", "random", "rule")

# What an agent acts on: (observation, instruction, context, action names).
State = tuple[dict[str, Any], str, list[MemoryEntry], list[str]]
# An agent that picks the executed action: a state's four parts -> action name; BatchActor: states -> names.
Actor = Callable[[dict[str, Any], str, Sequence[MemoryEntry], Sequence[str]], str]
BatchActor = Callable[[list[State]], list[str]]


@dataclass
class Demonstration:
    """One step the agent learns from: its input and the teacher's action."""

    observation: dict[str, Any]
    instruction: str
    context: list[MemoryEntry]
    action_names: list[str]
    action: str
    goal: str | None = None  # the teacher's current goal, its objects resolved, or "explore"

    @property
    def seen(self) -> int | None:
        """:func:`sighting` of this step's goal: where the agent can read the object it needs next."""
        return sighting(self.goal, self.observation, self.context)

    @property
    def from_memory(self) -> bool:
        """Whether only the memory shows the object this step's goal needs: it was seen, but not in this view."""
        seen = self.seen
        return seen is not None and seen != self.observation["env_step"]


def sighting(goal: str | None, observation: dict[str, Any], context: Sequence[MemoryEntry]) -> int | None:
    """The step at which the object ``goal`` acts on next was last seen: the current step when it is in view,
    else the latest context entry whose view shows it; ``None`` for no goal or ``"explore"``. The object acted on
    next is the goal's last ``the``: ``"pick up the red ball"`` -> red ball, ``"put the red ball next to the
    blue box"`` (said while holding the ball) -> blue box.

    Examples:
        >>> sighting("go to the red ball", {"env_step": 5, "objects": [{"name": "red ball"}]}, [])
        5
        >>> sighting("explore", {"env_step": 5, "objects": []}, []) is None
        True
    """
    if not goal or goal == EXPLORE:
        return None
    name = goal.rsplit("the ", 1)[-1]

    def shows(view: dict[str, Any]) -> bool:
        return any(o["name"] == name for o in view["objects"])

    if shows(observation):
        return observation["env_step"]
    return max((entry.step for entry in context if shows(entry.observation)), default=None)


def rule_keep(entry: MemoryEntry, context: Sequence[MemoryEntry]) -> bool:
    """The ``rule`` gate: what the agent can know decides. Keeps the first step, a view showing an object or door
    that no context observation shows, and steps whose effect later views do not show (passing a door, putting
    something down)."""
    if entry.step == 0:
        return True
    if entry.success and entry.action.startswith(("go through", "put down")):
        return True
    remembered = {o["name"] for e in context for o in e.observation["objects"]}
    return any(o["name"] not in remembered for o in entry.observation["objects"])


def memory_gate(policy: str, rate: float, rng: np.random.Generator) -> KeepGate:
    """The keep decision b of memory policy ``policy`` (``rate``: its keep rate when ``"random"``, drawn from
    ``rng``), from the step's entry and the context the agent had."""

    def gate(entry: MemoryEntry, context: Sequence[MemoryEntry]) -> bool:
        if policy == "complete":
            return True
        if policy == "none":
            return False
        if policy == "random":
            return bool(rng.random() < rate)
        return rule_keep(entry, context)

    return gate


def demonstrations(
    env: Any,
    episode_index: int,
    *,
    policy: str,
    rate: float,
    horizon: int | None,
    action_noise: float,
    rng: np.random.Generator,
    actor: Actor | None = None,
) -> list[Demonstration]:
    """Play one episode with the teacher under ``policy``; every step it took is one demonstration.

    Args:
        env: a ``BabyAIEBEnv`` (rendered: the agent sees images).
        episode_index: which episode of its split.

    Keyword Args:
        policy: one of :data:`MEMORY_POLICIES`; ``rate``: its keep rate when ``"random"``.
        horizon: the most entries in the context (``None``: unlimited).
        action_noise: chance per step of executing a random action instead of the teacher's (label unchanged).
        rng: drives the policy, the noise and the teacher's exploration.
        actor: if given, it chooses every executed action (no ``action_noise``) and the teacher only labels.
    """
    episode = teacher_episode(env, episode_index, policy=policy, rate=rate, horizon=horizon,
                              action_noise=action_noise, rng=rng, played=actor is not None)  # fmt: skip
    return play_episodes([episode], None if actor is None else lambda states: [actor(*s) for s in states])[0]


def teacher_episode(
    env: Any,
    episode_index: int,
    *,
    policy: str,
    rate: float,
    horizon: int | None,
    action_noise: float,
    rng: np.random.Generator,
    played: bool = False,
) -> Generator[State, str, list[Demonstration]]:
    """:func:`demonstrations` as a generator, for :func:`play_episodes`: with ``played`` it yields each state the
    agent must act in and is sent the action it executed; it returns the episode's demonstrations."""
    if policy not in MEMORY_POLICIES:
        raise ValueError(f"memory policy {policy!r} is not one of {MEMORY_POLICIES}")
    teacher = ContextPlanner(
        PlannerConfig(p_random_action=0.0, p_hallucinate=0.0, p_distract=0.0, seed=int(rng.integers(2**31)))
    )
    observation, done = env.reset(episode_index), False
    instruction, names = env.episode_language_instruction, list(env.language_skill_set)
    bank, out, gate = MemoryBank(horizon), [], memory_gate(policy, rate, rng)
    while not done:
        context = bank.context()
        response, goal = teacher.act_with_goal(observation, instruction, context, names)
        action = response["executable_plan"][0]["action_name"]
        out.append(Demonstration(observation, instruction, context, names, action, goal))
        if played:
            executed = yield observation, instruction, context, names
        else:
            executed = str(rng.choice(names)) if rng.random() < action_noise else action
        observation, _, done, _, _ = play_memory_step(env, bank, observation, executed, gate)
    return out


def play_episodes(
    episodes: Sequence[Generator[State, str, list[Demonstration]]], actor: BatchActor | None = None
) -> list[list[Demonstration]]:
    """Run :func:`teacher_episode` generators to their ends; those the agent plays advance in lockstep, one
    ``actor`` call per step for all that are still running (a batched forward pass where the actor is one).
    Returns each episode's demonstrations, in order."""
    results: list[list[Demonstration] | None] = [None] * len(episodes)
    waiting: dict[int, State] = {}

    def advance(k: int, action: str | None) -> None:
        try:
            waiting[k] = episodes[k].send(action)
        except StopIteration as end:
            waiting.pop(k, None)
            results[k] = end.value

    for k in range(len(episodes)):
        advance(k, None)
    while waiting:
        if actor is None:
            raise ValueError("an episode the agent plays (played=True) needs an actor")
        keys = list(waiting)
        for k, action in zip(keys, actor([waiting[k] for k in keys]), strict=True):
            advance(k, action)
    return results  # type: ignore[return-value]


def backbone_actor(backbone: Any, replies: dict[int, str] | None = None) -> BatchActor:
    """A backbone (``act_and_embed``) as a :data:`BatchActor`: one batched call per lockstep step, each reply
    decoded by name; an unreadable one is the empty plan, an invalid action, as ``MemoryControlEnv`` plays it.
    ``replies``, if given, receives each reply under the ``id`` of the observation it answered."""
    from memctrl.envs.memory_env import first_action

    def act(states: list[State]) -> list[str]:
        texts, _ = backbone.act_and_embed(*(list(part) for part in zip(*states, strict=True)))
        if replies is not None:
            replies.update((id(state[0]), text) for state, text in zip(states, texts, strict=True))
        return [first_action(text, state[3]) for text, state in zip(texts, states, strict=True)]

    return act
