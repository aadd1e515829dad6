"""Gates: what decides b, the keep/discard bit, as policies over ``MemoryControlEnv``'s observation.

- ``none``: never keep (no memory); ``complete``: always keep (cut to the horizon by the memory bank);
- ``simple``: the agent itself is asked (the env's ``agent_keep``, μ_Simple of the paper);
- ``head``: μ, thresholded at p = 0.5 at evaluation, sampled while training online;
- ``random``: keep with probability p, set to a given head's keep rate (a control any learned gate must beat);
- ``random_first``: ``random``, except that the first step of an episode is always kept (the start is where an
  agent most needs a memory, so a random control that keeps it is the fairer one); :func:`rate_after_first`
  lowers the rate of the other steps so that the expected keep rate stays the copied head's;
- ``novelty``: keep iff the embedding's cosine similarity to every kept entry is below a threshold;
- ``rule``: :func:`keep_rule`, a hand-written rule on what the agent can know (the env computes it as
  ``rule_keep``). It is the strongest gate here that does not learn.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from memctrl.heads import MemoryHead, make_memory_actor
from memctrl.labels import UnseenEffect
from memctrl.memory import MemoryEntry

GATES = ("none", "complete", "simple", "head", "random", "random_first", "novelty", "rule")


def keep_rule(
    observation: dict[str, Any],
    context: Sequence[MemoryEntry],
    action: str,
    *,
    first: bool,
    unseen_effect: UnseenEffect | None = None,
) -> bool:
    """Keep the first step, any view showing an object that no context entry shows, and any step whose effect
    later views will not show (the env's ``unseen_effect``: in BabyAI-EB, passing a door or putting something
    down; an env without one has no such steps).

    It reads only what the agent is given: the view's ``objects`` (what its description lists), the context it
    holds and the action it proposes.
    """
    shown = {obj["name"] for entry in context for obj in entry.observation.get("objects", ())}
    new = any(obj["name"] not in shown for obj in observation.get("objects", ()))
    return first or new or (unseen_effect is not None and unseen_effect(action))


class _Constant(nn.Module):
    def __init__(self, value: float) -> None:
        super().__init__()
        self.value = value

    def forward(self, embedding: torch.Tensor) -> torch.Tensor:
        return torch.full((*embedding.shape[:-1], 1), self.value)


class _Threshold(nn.Module):
    def __init__(self, threshold: float) -> None:
        super().__init__()
        self.threshold = threshold

    def forward(self, max_similarity: torch.Tensor) -> torch.Tensor:
        return (max_similarity < self.threshold).float()


class _Bernoulli(nn.Module):
    def __init__(self, p: float, seed: int) -> None:
        super().__init__()
        self.p = p
        self.generator = torch.Generator().manual_seed(seed)

    def forward(self, embedding: torch.Tensor) -> torch.Tensor:
        return (torch.rand((*embedding.shape[:-1], 1), generator=self.generator) < self.p).float()


class _BernoulliKeepFirst(_Bernoulli):
    def forward(self, first_step: torch.Tensor) -> torch.Tensor:
        return torch.maximum(super().forward(first_step), first_step.float())


class _Copy(nn.Module):
    def forward(self, agent_keep: torch.Tensor) -> torch.Tensor:
        return agent_keep.float()


class _Gate(TensorDictModuleBase):
    """A rule gate: ``action = rule(tensordict[in_key])``, written straight into the tensordict.

    ``TensorDictModule`` would pass every output through ``TensorDict.from_any``, which (tensordict 0.14) calls
    ``importlib.util.find_spec("pandas")`` each time: on a CPU step of the planner that search alone costs more
    than the gate.
    """

    def __init__(self, rule: nn.Module, in_key: str) -> None:
        super().__init__()
        self.rule = rule
        self.in_keys = [in_key]
        self.out_keys = ["action"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set("action", self.rule(tensordict.get(self.in_keys[0])))
        return tensordict


def rate_after_first(keep_rate: float, mean_steps: float) -> float:
    """The keep probability of the steps after the first that gives an episode of ``mean_steps`` steps the
    expected keep fraction ``keep_rate`` when its first step is always kept (to first order in the length)."""
    first = 1.0 / max(1.0, mean_steps)
    return min(1.0, max(0.0, (keep_rate - first) / (1.0 - first))) if first < 1.0 else keep_rate


def make_gate(
    name: str,
    *,
    head: MemoryHead | None = None,
    keep_rate: float | None = None,
    novelty_threshold: float = 0.9,
    seed: int = 0,
) -> TensorDictModuleBase:
    """A policy writing ``action`` (b, float ``(B, 1)``) for the gate ``name`` (one of ``GATES``)."""
    if name == "none":
        return _Gate(_Constant(0.0), "embedding")
    if name == "complete":
        return _Gate(_Constant(1.0), "embedding")
    if name == "simple":
        return _Gate(_Copy(), "agent_keep")
    if name == "novelty":
        return _Gate(_Threshold(novelty_threshold), "max_similarity")
    if name == "rule":
        return _Gate(_Copy(), "rule_keep")
    if name in ("random", "random_first"):
        if keep_rate is None or not 0.0 <= keep_rate <= 1.0:
            raise ValueError(f"the {name} gate needs keep_rate in [0, 1], got {keep_rate!r}")
        if name == "random":
            return _Gate(_Bernoulli(keep_rate, seed), "embedding")
        return _Gate(_BernoulliKeepFirst(keep_rate, seed), "first_step")
    if name == "head":
        if head is None:
            raise ValueError("the head gate needs a trained MemoryHead (head=...)")
        return make_memory_actor(head)
    raise ValueError(f"unknown gate {name!r}; valid gates: {GATES}")
