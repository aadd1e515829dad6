"""The label rules μ_offline is trained on, one function per rule, over one expert episode's steps.

- ``paper``: positive if the expert's action was valid or its episode succeeded (the paper's rule);
- ``hindsight`` (ours): positive if the episode needed this entry of memory later and the memory did not already
  hold it: the observation shows an object the instruction names or a later valid action targets that no kept
  entry shows; or its action made task progress; or its action changed what no later observation shows (the env's
  ``unseen_effect``: in BabyAI-EB, passing a door or putting an object down). The context is the one the rule's own
  labels build, cut to the horizon.

The hindsight rule needs two facts only the env can supply: which objects a view shows (``step["visible"]``,
from the observation's ``objects``) and which object an action targets (the env's ``action_target``). An env
that supplies neither (EmbodiedBench's adapters) is refused by :func:`check_rule`, never silently reduced to
"task progress rose". An env without ``unseen_effect`` has no such actions.
"""

from __future__ import annotations

import re
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

LABEL_RULES = ("paper", "hindsight")
# An env's ``unseen_effect(action)``: whether no later view shows the action's effect (memory is its only record).
UnseenEffect = Callable[[str], bool]

# One step of an expert episode: ``visible`` (names in view), ``action``, ``valid``, ``progress`` (whether the
# action raised ``task_progress``).
Step = dict[str, Any]


def check_rule(rule: str, env: Any) -> None:
    """Raise ``ValueError`` unless ``rule`` is a label rule that ``env`` supplies the facts for."""
    if rule not in LABEL_RULES:
        raise ValueError(f"unknown label rule {rule!r}; valid rules: {list(LABEL_RULES)}")
    if rule == "hindsight" and getattr(env, "action_target", None) is None:
        raise ValueError(
            f"the hindsight label rule needs the env to name each action's target object and each view's "
            f"objects, and {type(env).__name__} does not; train on expert.labels=paper and leave the "
            f"head_hindsight method out of eval.methods"
        )


def paper_labels(steps: Sequence[Step], success: bool) -> list[float]:
    """1 where the expert's action was valid or its episode succeeded."""
    return [float(step["valid"] or success) for step in steps]


def hindsight_labels(
    steps: Sequence[Step],
    instruction: str,
    *,
    action_target: Callable[[str], str | None],
    unseen_effect: UnseenEffect | None = None,
    horizon: int | None = None,
) -> list[float]:
    """1 where a later step needed this entry and the (horizon-cut) memory the rule built did not hold it."""
    labels: list[float] = []
    context: deque[set[str]] = deque(maxlen=horizon)  # what each kept entry shows, newest last
    for t, step in enumerate(steps):
        later = {action_target(s["action"]) for s in steps[t + 1 :] if s["valid"]} - {None}
        relevant = {name for name in step["visible"] if name in later or names_object(instruction, name)}
        keep = bool(relevant - set().union(*context)) or step["progress"] or changes_unseen(step, unseen_effect)
        labels.append(float(keep))
        if keep:
            context.append(step["visible"])
    return labels


def changes_unseen(step: Step, unseen_effect: UnseenEffect | None) -> bool:
    """A valid step whose effect later observations do not show, as the env's ``unseen_effect`` says."""
    return bool(step["valid"] and unseen_effect is not None and unseen_effect(step["action"]))


def names_object(instruction: str, name: str) -> bool:
    """Whether ``instruction`` names the object ``name`` as a whole word."""
    return re.search(rf"\b{re.escape(name)}\b", instruction) is not None
