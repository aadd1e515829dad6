"""Gates: what decides b, the keep/discard bit, as policies over ``MemoryControlEnv``'s observation.

- ``none``: never keep (no memory); ``complete``: always keep (cut to the horizon by the memory bank);
- ``simple``: the agent itself is asked (the env's ``agent_keep``, μ_Simple of the paper);
- ``head``: μ, thresholded at p = 0.5 at evaluation, sampled while training online;
- ``random``: keep with probability p, set to a given head's keep rate (a control any learned gate must beat);
- ``novelty``: keep iff the embedding's cosine similarity to every kept entry is below a threshold.
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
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


def make_gate(
    name: str,
    *,
    head: MemoryHead | None = None,
    keep_rate: float | None = None,
    novelty_threshold: float = 0.9,
    seed: int = 0,
) -> TensorDictModule:
    """A policy writing ``action`` (b, float ``(B, 1)``) for the gate ``name`` (one of ``GATES``)."""
    if name == "none":
        return TensorDictModule(_Constant(0.0), in_keys=["embedding"], out_keys=["action"])
    if name == "complete":
        return TensorDictModule(_Constant(1.0), in_keys=["embedding"], out_keys=["action"])
    if name == "simple":
        return TensorDictModule(_Copy(), in_keys=["agent_keep"], out_keys=["action"])
    if name == "novelty":
        return TensorDictModule(
            _Threshold(novelty_threshold), in_keys=["max_similarity"], out_keys=["action"]
        )
    if name == "random":
        if keep_rate is None or not 0.0 <= keep_rate <= 1.0:
            raise ValueError(f"the random gate needs keep_rate in [0, 1], got {keep_rate!r}")
        return TensorDictModule(_Bernoulli(keep_rate, seed), in_keys=["embedding"], out_keys=["action"])
    if name == "head":
        if head is None:
            raise ValueError("the head gate needs a trained MemoryHead (head=...)")
        return make_memory_actor(head)
    raise ValueError(f"unknown gate {name!r}; valid gates: {GATES}")
