"""BabyAI-EB's instruction language: what the agent is told (tasks.py verifies that it was done).

An instruction is a small tree (``Instruction`` of ``Goal`` s over object references); ``render_instruction``
writes it as the text the agent reads and ``parse_instruction`` reads that text back (they round-trip exactly).
The grammar, in BabyAI's lower-case style:

    instruction := goals | "if you see a " NAME ", " goals "; otherwise " goals [". " note]
    goals       := goal (", then " goal)*
    goal        := "go to " ref | "pick up " ref | "open " ref | "put " ref " next to " ref
    ref         := "the " COLOR " " TYPE                                  (a named object or door)
                 | "the thing that opens the " COLOR " door"              (the key of that colour)
                 | "the door that the " COLOR " key fits"                 (the door of that colour)
                 | "something you could store things in"                  (the only box in the world)
                 | "something you could throw"                            (the only ball in the world)
                 | "the " TYPE " that was on your " (left|right) " when you started"
                 | "the " TYPE " in the same room as the " COLOR " " TYPE
                 | "the " TYPE " in the room where you started"
                 | "it"                                                   (the previous goal's object)
    note        := one of ``NOTE_TEMPLATES`` about a named object (distracting detail)
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

from minigrid.core.constants import COLOR_NAMES

OBJECT_TYPES = ("ball", "box", "key")
PURPOSES = {"box": "something you could store things in", "ball": "something you could throw"}
NOTE_TEMPLATES = (
    "you may notice the {} on the way, but it does not matter",
    "do not bother with the {}",
    "the {} is not part of this task",
)
Verb = Literal["go to", "pick up", "open", "put"]


@dataclass(frozen=True)
class Named:
    """``the {color} {type}``: one object or door, named by colour and type (unique in an episode)."""

    color: str
    type: str

    @property
    def name(self) -> str:
        return f"{self.color} {self.type}"


@dataclass(frozen=True)
class OpensDoor:
    """``the thing that opens the {color} door``: common sense for the key of that colour."""

    color: str


@dataclass(frozen=True)
class FitsKey:
    """``the door that the {color} key fits``: common sense for the door of that colour."""

    color: str


@dataclass(frozen=True)
class ForPurpose:
    """``something you could store things in`` (a box) / ``something you could throw`` (a ball); unique."""

    type: str


@dataclass(frozen=True)
class StartSide:
    """``the {type} that was on your {side} when you started``: relative to the step-0 view."""

    type: str
    side: Literal["left", "right"]


@dataclass(frozen=True)
class SameRoomAs:
    """``the {type} in the same room as the {anchor}``."""

    type: str
    anchor: Named


@dataclass(frozen=True)
class StartRoom:
    """``the {type} in the room where you started``."""

    type: str


@dataclass(frozen=True)
class It:
    """``it``: the object of the previous goal."""


Ref = Named | OpensDoor | FitsKey | ForPurpose | StartSide | SameRoomAs | StartRoom | It


@dataclass(frozen=True)
class Goal:
    """One subgoal: ``verb`` applied to ``obj`` (and, for ``put``, next to ``fixed``)."""

    verb: Verb
    obj: Ref
    fixed: Ref | None = None


@dataclass(frozen=True)
class Note:
    """Distracting detail: ``NOTE_TEMPLATES[template]`` about ``obj``; it never changes what must be done."""

    template: int
    obj: Named


@dataclass(frozen=True)
class Instruction:
    """A parsed instruction: do ``goals`` in order, or, with a ``condition``, ``goals`` if an object named
    ``condition`` exists in the world, else ``otherwise``."""

    goals: tuple[Goal, ...]
    condition: Named | None = None
    otherwise: tuple[Goal, ...] = ()
    note: Note | None = None

    def mentioned_names(self) -> list[str]:
        """Every object or door name the text mentions, in order of appearance, without repeats.

        ``OpensDoor`` / ``FitsKey`` mention both the key and the door of their colour.
        """
        refs: list[Ref] = [self.condition] if self.condition else []
        for goal in (*self.goals, *self.otherwise):
            refs += [goal.obj] + ([goal.fixed] if goal.fixed else [])
        names: list[str] = []
        for ref in refs:
            if isinstance(ref, Named):
                names.append(ref.name)
            elif isinstance(ref, OpensDoor | FitsKey):
                names += [f"{ref.color} key", f"{ref.color} door"]
            elif isinstance(ref, SameRoomAs):
                names.append(ref.anchor.name)
        if self.note:
            names.append(self.note.obj.name)
        return list(dict.fromkeys(names))


def render_ref(ref: Ref) -> str:
    """The text of one object reference (see the module grammar)."""
    if isinstance(ref, Named):
        return f"the {ref.name}"
    if isinstance(ref, OpensDoor):
        return f"the thing that opens the {ref.color} door"
    if isinstance(ref, FitsKey):
        return f"the door that the {ref.color} key fits"
    if isinstance(ref, ForPurpose):
        return PURPOSES[ref.type]
    if isinstance(ref, StartSide):
        return f"the {ref.type} that was on your {ref.side} when you started"
    if isinstance(ref, SameRoomAs):
        return f"the {ref.type} in the same room as the {ref.anchor.name}"
    if isinstance(ref, StartRoom):
        return f"the {ref.type} in the room where you started"
    return "it"


def _render_goal(goal: Goal) -> str:
    if goal.verb == "put":
        return f"put {render_ref(goal.obj)} next to {render_ref(goal.fixed)}"
    return f"{goal.verb} {render_ref(goal.obj)}"


def _render_goals(goals: tuple[Goal, ...]) -> str:
    return ", then ".join(_render_goal(g) for g in goals)


def render_instruction(instruction: Instruction) -> str:
    """The text of ``instruction``; ``parse_instruction`` inverts it exactly.

    Examples:
        >>> render_instruction(Instruction((Goal("pick up", Named("red", "ball")),)))
        'pick up the red ball'
    """
    text = _render_goals(instruction.goals)
    if instruction.condition is not None:
        text = f"if you see a {instruction.condition.name}, {text}; otherwise {_render_goals(instruction.otherwise)}"
    if instruction.note is not None:
        text += ". " + NOTE_TEMPLATES[instruction.note.template].format(instruction.note.obj.name)
    return text


_COLOR = "(" + "|".join(COLOR_NAMES) + ")"
_TYPE = "(ball|box|key|door)"
_REF_PATTERNS = (
    (re.compile(rf"the thing that opens the {_COLOR} door"), lambda m: OpensDoor(m[1])),
    (re.compile(rf"the door that the {_COLOR} key fits"), lambda m: FitsKey(m[1])),
    (re.compile(r"the (ball|box|key) that was on your (left|right) when you started"), lambda m: StartSide(*m.groups())),
    (re.compile(rf"the (ball|box|key) in the same room as the {_COLOR} {_TYPE}"), lambda m: SameRoomAs(m[1], Named(m[2], m[3]))),
    (re.compile(r"the (ball|box|key) in the room where you started"), lambda m: StartRoom(m[1])),
    (re.compile(rf"the {_COLOR} {_TYPE}"), lambda m: Named(m[1], m[2])),
)  # fmt: skip


def parse_ref(text: str) -> Ref:
    """Read one object reference; raises ``ValueError`` for text outside the grammar."""
    if text == "it":
        return It()
    for type_, phrase in PURPOSES.items():
        if text == phrase:
            return ForPurpose(type_)
    for pattern, build in _REF_PATTERNS:
        if match := pattern.fullmatch(text):
            return build(match)
    raise ValueError(f"cannot read object reference {text!r}")


def _parse_goal(text: str) -> Goal:
    if text.startswith("put ") and " next to " in text:
        moved, fixed = text[len("put ") :].split(" next to ", 1)
        return Goal("put", parse_ref(moved), parse_ref(fixed))
    for verb in ("go to", "pick up", "open"):
        if text.startswith(verb + " "):
            return Goal(verb, parse_ref(text[len(verb) + 1 :]))
    raise ValueError(f"cannot read goal {text!r}; goals start with 'go to', 'pick up', 'open' or 'put'")


def _parse_goals(text: str) -> tuple[Goal, ...]:
    return tuple(_parse_goal(part) for part in text.split(", then "))


def parse_instruction(text: str) -> Instruction:
    """Read an instruction written by ``render_instruction``.

    Args:
        text: the instruction, e.g. ``"pick up the red ball, then put it next to the blue box"``.

    Returns:
        The ``Instruction`` tree; ``render_instruction(parse_instruction(text)) == text``.

    Raises:
        ValueError: for text outside the grammar (the message quotes the part that failed).

    Examples:
        >>> parsed = parse_instruction("if you see a purple box, pick up the red ball; otherwise go to the blue key")
        >>> parsed.condition, parsed.otherwise
        (Named(color='purple', type='box'), (Goal(verb='go to', obj=Named(color='blue', type='key'), fixed=None),))
    """
    main, _, note_text = text.partition(". ")
    note = None
    if note_text:
        for k, template in enumerate(NOTE_TEMPLATES):
            prefix, suffix = template.split("{}")
            if note_text.startswith(prefix) and note_text.endswith(suffix):
                ref = parse_ref("the " + note_text[len(prefix) : len(note_text) - len(suffix)])
                if isinstance(ref, Named):
                    note = Note(k, ref)
                    break
        if note is None:
            raise ValueError(f"cannot read note {note_text!r}")
    if not main.startswith("if you see a "):
        return Instruction(_parse_goals(main), note=note)
    condition_text, _, rest = main[len("if you see a ") :].partition(", ")
    then_text, sep, else_text = rest.partition("; otherwise ")
    condition = parse_ref("the " + condition_text)
    if not sep or not isinstance(condition, Named):
        raise ValueError(f"cannot read conditional {main!r}; expected 'if you see a X, ...; otherwise ...'")
    return Instruction(_parse_goals(then_text), condition, _parse_goals(else_text), note)
