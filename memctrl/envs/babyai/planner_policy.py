"""``ContextPlanner``: the rule-based policy of the CPU stand-in agent. It is NOT an MLLM.

Its knowledge of the world is exactly the current observation plus the context it is handed (past
observations, the actions taken there and the env's feedback); it keeps no state between calls, apart from
the random generator that drives its imperfections. Each call it:

1. parses the instruction (``memctrl.envs.babyai.instructions.parse_instruction``);
2. works out from what it knows which goals are done (a successful ``pick up the X`` in context or X in hand,
   a successful ``navigate to the X``, a door seen open, a successful put-down while facing the fixed object;
   goals are done in order, so every goal before one known done is done too),
   and which branch of a conditional holds: the condition object has been seen, or, once it has been in four
   rooms or 15 steps have passed without seeing it, the "otherwise" branch;
3. resolves the current goal's target from what it knows ("the ball that was on your left when you started"
   needs the step-0 observation, "the key in the same room as the grey box" needs both sightings);
4. acts on a known target (navigate, pick up, put down, open, fetching a locked door's key first), or explores:
   unlock a known locked door whose key it knows, open a closed door, go through an open door it has no record
   of going through; with nothing new to explore, leave through an open door in view half the time (the one
   passed longest ago), else turn. It does not count how long it has looked around, so exploring needs no
   memory of its own recent steps; what it needs memory for is what it saw and did. Doors a later "open" goal
   names are left closed.

Imperfections (``PlannerConfig``) mimic a weak MLLM, each drawn per call:

- ``p_random_action``: a uniformly random skill from the episode's list instead of the planned one;
- ``p_hallucinate``: navigate to an object or door the instruction mentions that it has NOT seen (as if it
  knew where it is); under BabyAI-EB's memory rule this is an invalid action;
- ``p_distract``: each context entry that shows nothing the instruction names adds this much to the chance of a
  random skill (capped at ``max_distraction``): irrelevant context degrades a small model's choices (the paper's
  "complete memory floods the MLLM with too much context"; Du et al., 2025, "context length alone hurts").

Without memory it forgets keys it passed, the objects it must put things next to, the starting view, the
condition it saw and the goals it finished, so memory selection matters to it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np

from memctrl.envs.babyai.instructions import (
    ForPurpose,
    Goal,
    Instruction,
    It,
    SameRoomAs,
    StartRoom,
    StartSide,
    parse_instruction,
)
from memctrl.envs.babyai.knowledge import Knowledge, instruction_refs, resolve
from memctrl.memory import MemoryEntry

PUT_DOWN = "put down the object in hand"
EXPLORE = "explore"  # the goal while the object acted on next is not yet known (ContextPlanner.act's "goal")
CONDITION_PATIENCE_ROOMS = 4  # rooms visited without seeing the condition object before taking "otherwise"
CONDITION_PATIENCE_STEPS = 15  # or env steps (read off the observation, so it works without memory too)


@dataclass(frozen=True)
class PlannerConfig:
    """The planner's imperfections (see the module docstring).

    Args:
        p_random_action: chance per call of a uniformly random skill.
        p_hallucinate: chance per call of navigating to an instruction object it has not seen.
        p_distract: added chance of a random skill per context entry showing nothing the instruction names.
        max_distraction: cap on the chance that distraction adds.
        seed: seeds the planner's random generator.
    """

    p_random_action: float = 0.1
    p_hallucinate: float = 0.1
    p_distract: float = 0.0
    max_distraction: float = 0.5
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("p_random_action", "p_hallucinate", "p_distract", "max_distraction"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name}={getattr(self, name)!r} must be a probability in [0, 1]")


@lru_cache(maxsize=1024)
def _parse(text: str) -> Instruction:
    return parse_instruction(text)  # pure; cached because every step re-reads the same instruction


def _key(door: str) -> str:
    return door.replace(" door", " key")


class ContextPlanner:
    """A stateless, context-limited planner standing in for a small MLLM (see the module docstring).

    Args:
        config: its imperfections and seed; defaults to ``PlannerConfig()``.

    Examples:
        >>> from memctrl.envs.babyai import BabyAIEBEnv
        >>> env = BabyAIEBEnv("base", render=False)
        >>> obs = env.reset(0)
        >>> response = ContextPlanner().act(obs, env.episode_language_instruction, [], env.language_skill_set)
        >>> response["executable_plan"][0]["action_name"] in env.language_skill_set
        True
    """

    def __init__(self, config: PlannerConfig | None = None) -> None:
        self.config = config or PlannerConfig()
        self.rng = np.random.default_rng(self.config.seed)

    def act(
        self,
        observation: dict[str, Any],
        instruction: str,
        context: Sequence[MemoryEntry],
        action_names: Sequence[str],
    ) -> dict[str, Any]:
        """One step's response in EmbodiedBench's JSON shape (:meth:`act_with_goal`'s, without the goal)."""
        return self.act_with_goal(observation, instruction, context, action_names)[0]

    def act_with_goal(
        self,
        observation: dict[str, Any],
        instruction: str,
        context: Sequence[MemoryEntry],
        action_names: Sequence[str],
    ) -> tuple[dict[str, Any], str | None]:
        """One step's response in EmbodiedBench's JSON shape, with a one-action ``executable_plan``.

        Args:
            observation: the current BabyAI-EB observation.
            instruction: the episode's instruction text.
            context: the memory entries the agent holds (its only knowledge of the past).
            action_names: the episode's ``language_skill_set``.

        Returns:
            ``({"visual_state_description", "reasoning_and_reflection", "language_plan", "executable_plan"},
            goal)``: ``goal`` is the goal it pursues, its objects resolved (``"pick up the red ball"``), or
            ``"explore"``; ``None`` when an imperfection chose the action.
        """
        knowledge = Knowledge.build(observation, context)
        parsed = _parse(instruction)
        # One draw decides the imperfection, so the generator advances the same way whatever is planned.
        draw = self.rng.random()
        mentioned = parsed.mentioned_names()
        unseen = [n for n in mentioned if n not in knowledge.objects]
        unseen = [n for n in unseen if f"navigate to the {n}" in action_names]
        irrelevant = sum(not any(o["name"] in mentioned for o in e.observation["objects"]) for e in context)
        p_random = self.config.p_random_action + min(
            self.config.max_distraction, self.config.p_distract * irrelevant
        )
        goal = None
        if draw < p_random:
            name, reason = str(self.rng.choice(list(action_names))), "I try something different."
        elif draw < p_random + self.config.p_hallucinate and unseen:
            target = str(self.rng.choice(unseen))
            name, reason = f"navigate to the {target}", f"The {target} must be around here."
        else:
            (name, reason), goal = self._plan(parsed, knowledge)
        if name not in action_names:
            name, reason = "turn left", reason + f" ('{name}' is not available; I look around instead.)"
        return {
            "visual_state_description": observation["description"],
            "reasoning_and_reflection": reason,
            "language_plan": f"Next I {name}.",
            "executable_plan": [{"action_id": list(action_names).index(name), "action_name": name}],
        }, goal

    def should_keep(
        self, observation: dict[str, Any], instruction: str, context: Sequence[MemoryEntry]
    ) -> bool:
        """The ``simple`` gate's rule: keep the observation iff it shows a door, or an object the instruction
        mentions (by name or by type), that no context observation shows; and always keep the starting view
        when the instruction refers to it."""
        parsed = _parse(instruction)
        names = set(parsed.mentioned_names())
        types = {"door"} | {
            ref.type
            for ref in instruction_refs(parsed)
            if isinstance(ref, ForPurpose | StartSide | SameRoomAs | StartRoom)
        }
        if observation["env_step"] == 0 and any(
            isinstance(r, StartSide | StartRoom) for r in instruction_refs(parsed)
        ):
            return True
        remembered = {o["name"] for entry in context for o in entry.observation["objects"]}
        return any(
            o["name"] not in remembered and (o["name"] in names or o["type"] in types) for o in observation["objects"]
        )  # fmt: skip

    # ---- planning ----
    def _plan(self, parsed: Instruction, k: Knowledge) -> tuple[tuple[str, str], str]:
        """``((action, reason), goal)``: ``goal`` is the current goal with its resolved objects (``"pick up the
        red ball"``, ``"put the red ball next to the blue box"``), or ``"explore"`` while an object it needs or
        the instruction's condition is not yet known."""
        goals = parsed.goals
        if parsed.condition is not None:
            cond = parsed.condition.name
            if cond in k.objects:
                goals = parsed.goals
            elif len(k.rooms_visited) >= CONDITION_PATIENCE_ROOMS or k.env_step >= CONDITION_PATIENCE_STEPS:
                goals = parsed.otherwise
            else:
                return self._explore(k, set(), f"I have not seen a {cond} yet, so I keep looking."), EXPLORE
        targets = self._resolve_all(goals, k)
        # Goals are done in order, so the one after the last goal known done is current (when every goal
        # looks done, the last one is retried).
        done = [self._done(g, t, f, k) for g, (t, f) in zip(goals, targets, strict=True)]
        current = min(max((i + 1 for i, d in enumerate(done) if d), default=0), len(goals) - 1)
        later_open = {
            t for g, (t, _) in list(zip(goals, targets, strict=True))[current + 1 :] if g.verb == "open" and t
        }
        goal, (target, fixed) = goals[current], targets[current]
        return self._act_goal(goal, target, fixed, k, later_open), _goal_text(goal.verb, target, fixed, k)

    def _resolve_all(self, goals: tuple[Goal, ...], k: Knowledge) -> list[tuple[str | None, str | None]]:
        out, previous = [], None
        for goal in goals:
            target = previous if isinstance(goal.obj, It) else resolve(goal.obj, k)
            fixed = resolve(goal.fixed, k) if goal.fixed is not None else None
            out.append((target, fixed))
            previous = target
        return out

    def _done(self, goal: Goal, target: str | None, fixed: str | None, k: Knowledge) -> bool:
        if target is None:
            return False
        if goal.verb == "pick up":
            return k.carrying == target or k.did(f"pick up the {target}")
        if goal.verb == "go to":
            return k.did(f"navigate to the {target}")
        if goal.verb == "open":
            return k.did(f"open the {target}") or k.objects.get(target, {}).get("state") == "open"
        # put: a valid put-down while holding the object and facing the fixed one.
        return any(
            action == PUT_DOWN and obs["carrying"] == target and any(
                o["name"] == fixed and o["direction"] == "ahead" and o["distance"] == 1 for o in obs["objects"]
            )
            for action, obs in k.succeeded
        )  # fmt: skip

    def _act_goal(
        self, goal: Goal, target: str | None, fixed: str | None, k: Knowledge, avoid: set[str]
    ) -> tuple[str, str]:
        verb = goal.verb
        if verb == "put" and target is not None and k.carrying == target:
            if fixed is None or fixed not in k.objects:
                return self._explore(k, avoid, f"I hold the {target} but do not know where to put it yet.")
            if k.facing(fixed):
                return PUT_DOWN, f"I am at the {fixed}; I put the {target} next to it."
            return f"navigate to the {fixed}", f"I take the {target} to the {fixed}."
        if target is None or target not in k.objects:
            what = f"the {target}" if target else "what the instruction refers to"
            return self._explore(k, avoid, f"I do not know where {what} is; I explore.")
        if verb == "go to":
            return f"navigate to the {target}", f"I go to the {target}."
        if verb == "open":
            door = k.objects[target]
            if door["state"] == "locked" and k.carrying != _key(target):
                return self._fetch(
                    _key(target), k, avoid, f"The {target} is locked; I need the {_key(target)}."
                )
            if k.facing(target):
                return f"open the {target}", f"I open the {target}."
            return f"navigate to the {target}", f"I go to the {target} to open it."
        return self._fetch(target, k, avoid, f"I need the {target}.")  # pick up (or put, before holding it)

    def _fetch(self, name: str, k: Knowledge, avoid: set[str], why: str) -> tuple[str, str]:
        if name not in k.objects:
            return self._explore(k, avoid, why + f" I have not seen the {name}; I explore.")
        if not k.facing(name):
            return f"navigate to the {name}", why + f" I go to the {name}."
        if k.carrying is not None:
            return PUT_DOWN, why + f" I put down the {k.carrying} to free my hands."
        return f"pick up the {name}", why + f" I pick up the {name}."

    def _explore(self, k: Knowledge, avoid: set[str], why: str) -> tuple[str, str]:
        doors = {n: o for n, o in k.objects.items() if o["type"] == "door" and n not in avoid}
        for name, door in doors.items():
            if door["state"] == "locked" and (k.carrying == _key(name) or _key(name) in k.objects):
                if k.carrying == _key(name):
                    if k.facing(name):
                        return f"open the {name}", why + f" I unlock the {name}."
                    return f"navigate to the {name}", why + f" I take the key to the {name}."
                return self._fetch(
                    _key(name), k, avoid, why + f" The {name} is locked and I know where its key is."
                )
        # Doors in view first (nearest first), then ones remembered; closed ones to open, open ones to pass.
        ranked = sorted(doors, key=lambda n: (n not in k.in_view, k.objects[n]["distance"], n))
        for name in ranked:
            if doors[name]["state"] == "closed":
                if k.facing(name):
                    return f"open the {name}", why + f" I open the {name}."
                return f"navigate to the {name}", why + f" I go to the closed {name}."
        fresh = [n for n in ranked if doors[n]["state"] == "open" and n not in k.gone_through]
        if fresh:
            return f"go through the {fresh[0]}", why + f" I go through the {fresh[0]}."
        # Nothing new to explore: half the time leave through an open door in view (the one passed longest
        # ago), else turn. A memoryless rule: how long it has looked around is not something it tracks.
        passed = [n for n in ranked if doors[n]["state"] == "open" and n in k.in_view]
        draw = self.rng.random()
        if passed and draw < 0.5:
            order = {d: i for i, d in enumerate(k.gone_through)}  # latest passage of each door
            name = min(passed, key=lambda n: order.get(n, -1))
            return f"go through the {name}", why + f" I go back through the {name}."
        side = "left" if self.rng.random() < 0.5 else "right"
        return f"turn {side}", why + " I look around."


def _goal_text(verb: str, target: str | None, fixed: str | None, k: Knowledge) -> str:
    """The current goal in words, with the objects it resolved; :data:`EXPLORE` while the one it acts on next is
    unknown (an unresolved reference, an object not yet seen, the put's place not yet seen)."""
    if target is None:
        return EXPLORE
    if verb == "put" and k.carrying == target:  # holding it: the place is what it needs next
        return f"put the {target} next to the {fixed}" if fixed in k.objects else EXPLORE
    if target not in k.objects:
        return EXPLORE
    return f"{'pick up' if verb == 'put' else verb} the {target}"  # a put's object is fetched first
