"""BabyAI-EB's tasks: an instruction (instructions.py) and how its success is verified.

A ``Task`` pairs an instruction with its targets resolved by the world generator (privileged knowledge, used
by the oracle) and a BabyAI verifier (``minigrid.envs.babyai.core.verifier``) that the env feeds every
low-level action. Sequences of three or more goals and conditionals are not expressible with BabyAI's own
``BeforeInstr`` (it nests only one level), so ``SequenceInstr`` and ``ConditionalInstr`` below generalise it
in the same manner over BabyAI's leaf instructions.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from minigrid.envs.babyai.core.verifier import (
    ActionInstr,
    GoToInstr,
    Instr,
    ObjDesc,
    OpenInstr,
    PickupInstr,
    PutNextInstr,
)

from memctrl.envs.babyai.instructions import Instruction, Verb, render_instruction


@dataclass(frozen=True)
class ResolvedGoal:
    """A goal with its objects resolved to names in the world (privileged: the world generator knows)."""

    verb: Verb
    target: str
    fixed: str | None = None


def leaf_instr(goal: ResolvedGoal, desc: ObjDesc | None = None) -> ActionInstr:
    """The BabyAI verifier for one resolved goal; ``desc`` overrides the target's description (e.g. a ``loc``)."""
    color, type_ = goal.target.split()
    desc = desc or ObjDesc(type_, color)
    if goal.verb == "go to":
        return GoToInstr(desc)
    if goal.verb == "pick up":
        return PickupInstr(desc)
    if goal.verb == "open":
        return OpenInstr(desc)
    fixed_color, fixed_type = goal.fixed.split()
    return PutNextInstr(desc, ObjDesc(fixed_type, fixed_color))


class SequenceInstr(Instr):
    """Do ``instrs`` in order: ``BeforeInstr`` generalised to any number of BabyAI leaf instructions.

    As in ``BeforeInstr``, the action that completes one subgoal is also shown to the next one (it may complete
    it too, and ``PickupInstr`` / ``PutNextInstr`` track what was carried from that step on).
    """

    def __init__(self, instrs: list[ActionInstr]):
        super().__init__()
        self.instrs = instrs
        self.index = 0

    def surface(self, env) -> str:
        return ", then ".join(instr.surface(env) for instr in self.instrs)

    def reset_verifier(self, env) -> None:
        super().reset_verifier(env)
        for instr in self.instrs:
            instr.reset_verifier(env)
        self.index = 0

    def verify(self, action) -> str:
        while self.index < len(self.instrs):
            status = self.instrs[self.index].verify(action)
            if status != "success":
                return status
            self.index += 1
        return "success"

    def update_objs_poss(self) -> None:
        for instr in self.instrs:
            instr.update_objs_poss()

    @property
    def progress(self) -> float:
        return self.index / len(self.instrs)


class ConditionalInstr(Instr):
    """``chosen`` must be done; doing ``other`` (the branch the condition rules out) first fails the episode.

    The failure is BabyAI's ``strict`` idea applied to the branch not taken: without it an agent could do both
    branches and never settle the condition.
    """

    def __init__(self, chosen: Instr, other: Instr):
        super().__init__()
        self.chosen = chosen
        self.other = other

    def surface(self, env) -> str:
        return self.chosen.surface(env)

    def reset_verifier(self, env) -> None:
        super().reset_verifier(env)
        self.chosen.reset_verifier(env)
        self.other.reset_verifier(env)

    def verify(self, action) -> str:
        status = self.chosen.verify(action)
        # Both branches see every action so that their carried-object bookkeeping stays current.
        if self.other.verify(action) == "success" and status != "success":
            return "failure"
        return status

    def update_objs_poss(self) -> None:
        self.chosen.update_objs_poss()
        self.other.update_objs_poss()


@dataclass
class Task:
    """One episode's task.

    Attributes:
        instruction: the parsed instruction (``text`` renders it).
        goals: the goals that must be done, in order, with targets resolved (the chosen branch of a
            conditional). The oracle reads these; the agent never sees them.
        verifier: the BabyAI instruction verifier; ``SequenceInstr`` even for a single goal.
        other_goals: the branch a conditional rules out (empty otherwise).
        condition_holds: whether a conditional's object exists (``None`` without a condition).
        verifier_status: ``"success"`` / ``"failure"`` once the verifier has settled the episode, else ``None``.
    """

    instruction: Instruction
    goals: tuple[ResolvedGoal, ...]
    verifier: Instr
    other_goals: tuple[ResolvedGoal, ...] = ()
    condition_holds: bool | None = None
    text: str = field(init=False)
    verifier_status: str | None = field(default=None, init=False)

    def __post_init__(self) -> None:
        self.text = render_instruction(self.instruction)

    @property
    def current_goal_index(self) -> int:
        """Index into ``goals`` of the first goal the verifier has not yet seen done."""
        seq = self.verifier.chosen if isinstance(self.verifier, ConditionalInstr) else self.verifier
        return min(seq.index, len(self.goals) - 1)

    @property
    def progress(self) -> float:
        """Fraction of ``goals`` done (EmbodiedBench's ``task_progress``)."""
        seq = self.verifier.chosen if isinstance(self.verifier, ConditionalInstr) else self.verifier
        return seq.progress
