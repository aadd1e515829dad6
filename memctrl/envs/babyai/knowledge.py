"""What the context planner can know at one step: the current observation and the context, nothing else.

``Knowledge`` gathers the objects, rooms, valid actions and the start view the call can see; ``resolve`` turns an
instruction's reference ("the ball in the room you started in", "the key that opens the red door") into the name
it stands for, or ``None`` while what decides it has not been seen. ``ContextPlanner`` (planner_policy.py) plans
on these; nothing here remembers anything between calls.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

from memctrl.envs.babyai.instructions import (
    FitsKey,
    ForPurpose,
    Instruction,
    Named,
    OpensDoor,
    Ref,
    SameRoomAs,
    StartRoom,
    StartSide,
)
from memctrl.memory import MemoryEntry


@dataclass
class Knowledge:
    """What one call knows: the current observation plus the context, nothing else."""

    objects: dict[str, dict]  # name -> its latest sighting
    in_view: dict[str, dict]  # name -> sighting in the current observation
    start: dict | None  # the step-0 observation, when at hand
    rooms_visited: set
    succeeded: list[tuple[str, dict]]  # (action, observation it was taken from), valid actions in context
    carrying: str | None
    env_step: int
    gone_through: list[str] = field(default_factory=list)  # doors, oldest first

    @classmethod
    def build(cls, observation: dict, context: Sequence[MemoryEntry]) -> Knowledge:
        objects: dict[str, dict] = {}
        start = observation if observation["env_step"] == 0 else None
        rooms, succeeded = {observation["agent_room"]}, []
        for entry in sorted(context, key=lambda e: e.step):
            obs = entry.observation
            objects.update((o["name"], o) for o in obs["objects"])
            rooms.add(obs["agent_room"])
            start = obs if obs["env_step"] == 0 else start
            if entry.success:
                succeeded.append((entry.action, obs))
        objects.update((o["name"], o) for o in observation["objects"])
        gone = [a[len("go through the ") :] for a, _ in succeeded if a.startswith("go through the ")]
        return cls(
            objects=objects,
            in_view={o["name"]: o for o in observation["objects"]},
            start=start,
            rooms_visited=rooms,
            succeeded=succeeded,
            carrying=observation["carrying"],
            env_step=observation["env_step"],
            gone_through=gone,
        )

    def facing(self, name: str) -> bool:
        """``name`` is in the cell right ahead."""
        obj = self.in_view.get(name)
        return obj is not None and obj["direction"] == "ahead" and obj["distance"] == 1

    def did(self, action: str) -> bool:
        return any(a == action for a, _ in self.succeeded)


def instruction_refs(parsed: Instruction) -> list[Ref]:
    refs: list[Ref] = []
    for goal in (*parsed.goals, *parsed.otherwise):
        refs += [goal.obj] + ([goal.fixed] if goal.fixed is not None else [])
    return refs


def resolve(ref: Ref, k: Knowledge) -> str | None:
    """The name ``ref`` stands for, from what the planner knows (``None``: cannot tell yet)."""
    if isinstance(ref, Named):
        return ref.name
    if isinstance(ref, OpensDoor):
        return f"{ref.color} key"
    if isinstance(ref, FitsKey):
        return f"{ref.color} door"
    if isinstance(ref, ForPurpose):
        return next((n for n, o in k.objects.items() if o["type"] == ref.type), None)
    if isinstance(ref, StartSide):
        if k.start is None:
            return None
        return next(
            (o["name"] for o in k.start["objects"] if o["type"] == ref.type and o["direction"] == ref.side),
            None,
        )
    if isinstance(ref, SameRoomAs):
        anchor = k.objects.get(ref.anchor.name)
        if anchor is None:
            return None
        return next(
            (n for n, o in k.objects.items() if o["type"] == ref.type and o["room"] == anchor["room"]), None
        )
    if isinstance(ref, StartRoom):
        if k.start is None:
            return None
        room = k.start["agent_room"]
        return next((n for n, o in k.objects.items() if o["type"] == ref.type and o["room"] == room), None)
    return None
