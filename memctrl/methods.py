"""The one table of evaluated methods: what each is, how its gate is built, what it needs, and whom it must beat.

Every module that names a method reads it from :data:`METHODS`; nothing parses a method's name. A method is

- a ``rule`` gate (no learning: ``simple``, ``novelty``, ``rule``),
- a learned ``head`` (μ, saved by a training stage under ``<output_dir>/heads/<name>``), or
- a ``control`` (``none``, ``complete``, and random gates at a head's keep rate).

``eval.methods`` lists exactly the methods evaluated; a control that copies a head's keep rate needs that head
in the list too (:func:`check_methods`). Heads are named by what trained them: ``head_paper`` (BCE on the paper's
labels), ``head_hindsight`` (BCE on our hindsight labels), ``head_rl`` (REINFORCE), ``head_counterfactual`` (BCE on
counterfactual labels from branched episodes of a random gate, ``collectors.counterfactual``) and ``head_cpi``
(counterfactual policy iteration: those labels collected under the current head, refitted, for several rounds).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

from memctrl.errors import ConfigError

# online.algorithm: what trains the online stage's head.
ONLINE_ALGORITHMS = ("reinforce", "counterfactual")


@dataclass(frozen=True)
class Method:
    """One row of the method table.

    Attributes:
        kind: ``"rule"``, ``"head"`` or ``"control"``.
        gate: the ``memctrl.gates.make_gate`` gate it runs.
        stage: the training stage that writes its head (heads only).
        labels: the label rule its head is trained on (offline and counterfactual heads).
        algorithm: the ``online.algorithm`` that trains it (online heads only).
        copies: the head whose evaluated keep rate it copies (random controls only).
        ask_agent_keep: the env must also ask the agent whether to keep (μ_Simple).
        babyai_only: it needs facts only BabyAI-EB supplies (which objects a view shows).
    """

    kind: Literal["rule", "head", "control"]
    gate: str
    stage: str | None = None
    labels: str | None = None
    algorithm: str | None = None
    copies: str | None = None
    ask_agent_keep: bool = False
    babyai_only: bool = False


# In the order results.md lists them; ``eval.methods: auto`` evaluates every method a run makes, in this order.
METHODS: dict[str, Method] = {
    "none": Method("control", "none"),
    "complete": Method("control", "complete"),
    "simple": Method("rule", "simple", ask_agent_keep=True),
    "head_paper": Method("head", "head", stage="offline", labels="paper"),
    "head_rl": Method("head", "head", stage="online", algorithm="reinforce"),
    "random_paper": Method("control", "random", copies="head_paper"),
    "random_rl": Method("control", "random", copies="head_rl"),
    "novelty": Method("rule", "novelty"),
    "head_hindsight": Method("head", "head", stage="offline", labels="hindsight"),
    "random_hindsight": Method("control", "random", copies="head_hindsight"),
    "rule": Method("rule", "rule", babyai_only=True),
    "random1_paper": Method("control", "random_first", copies="head_paper"),
    "random1_hindsight": Method("control", "random_first", copies="head_hindsight"),
    "random1_rl": Method("control", "random_first", copies="head_rl"),
    "head_counterfactual": Method("head", "head", stage="counterfactual", labels="counterfactual"),
    "random_counterfactual": Method("control", "random", copies="head_counterfactual"),
    "random1_counterfactual": Method("control", "random_first", copies="head_counterfactual"),
    "head_cpi": Method("head", "head", stage="online", labels="counterfactual", algorithm="counterfactual"),
    "random_cpi": Method("control", "random", copies="head_cpi"),
    "random1_cpi": Method("control", "random_first", copies="head_cpi"),
}

# The rivals in the paired table, in column order: a head must beat the strongest gates that do not learn.
RIVALS = ("none", "complete", "novelty", "rule", "random", "random1")


def available_methods(trained: set[str], *, babyai: bool) -> list[str]:
    """What ``eval.methods: auto`` evaluates: every method whose head (or copied head) is in ``trained`` and that the
    env supports, in table order."""
    out = []
    for name, method in METHODS.items():
        head = name if method.kind == "head" else method.copies
        if (head is None or head in trained) and (babyai or not method.babyai_only):
            out.append(name)
    return out


def trained_by(stage: str) -> list[str]:
    """The heads ``stage`` trains, in table order."""
    return [name for name, method in METHODS.items() if method.kind == "head" and method.stage == stage]


def rivals(head: str) -> dict[str, str]:
    """The methods ``head`` is compared with in the paired table, by column: ``random`` / ``random1`` are the
    random controls at its own keep rate."""
    out = {name: name for name in RIVALS if name in METHODS}
    for name, method in METHODS.items():
        if method.copies == head:
            out["random" if method.gate == "random" else "random1"] = name
    return out


def check_methods(methods: Sequence[str], *, babyai: bool = True) -> None:
    """Raise ``ConfigError`` on an unknown method, a control without the head it copies, or a BabyAI-only method
    on another env."""
    for name in methods:
        if name not in METHODS:
            raise ConfigError(f"eval.methods has unknown method {name!r}; valid methods: {list(METHODS)}")
        method = METHODS[name]
        if method.copies and method.copies not in methods:
            raise ConfigError(
                f"eval.methods has {name!r}, which copies the keep rate of {method.copies!r}: "
                f"add {method.copies!r} to eval.methods or remove {name!r}"
            )
        if method.babyai_only and not babyai:
            raise ConfigError(
                f"method {name!r} reads which objects each view shows, which only BabyAI-EB supplies; "
                f"remove it from eval.methods"
            )


def evaluation_order(methods: Sequence[str]) -> list[str]:
    """``methods`` with every head before the controls that copy its keep rate."""
    return sorted(methods, key=lambda name: METHODS[name].copies is not None)
