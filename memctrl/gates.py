"""Gates: what decides b, the keep/discard bit, as policies over ``MemoryControlEnv``'s observation.

- ``none``: never keep (no memory); ``complete``: always keep (cut to the horizon by the memory bank);
- ``simple``: the agent itself is asked (the env's ``agent_keep``, μ_Simple of the paper);
- ``head``: μ, thresholded at p = 0.5 at evaluation, sampled while training online;
- ``random``: keep with probability p, set to a given head's keep rate (a control any learned gate must beat);
- ``novelty``: keep iff the embedding's cosine similarity to every kept entry is below a threshold.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from memctrl.heads import MemoryHead, make_memory_actor

GATES = ("none", "complete", "simple", "head", "random", "novelty")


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
    if name == "random":
        if keep_rate is None or not 0.0 <= keep_rate <= 1.0:
            raise ValueError(f"the random gate needs keep_rate in [0, 1], got {keep_rate!r}")
        return _Gate(_Bernoulli(keep_rate, seed), "embedding")
    if name == "head":
        if head is None:
            raise ValueError("the head gate needs a trained MemoryHead (head=...)")
        return make_memory_actor(head)
    raise ValueError(f"unknown gate {name!r}; valid gates: {GATES}")
