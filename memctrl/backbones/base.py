"""The frozen agent ("backbone") contract: the MLLM M of the paper, or a CPU stand-in for it.

Per env step a backbone does two jobs on the current observation O_c, the instruction I and the context c:
``a = M_a(O_c, I, c)`` (a response in EmbodiedBench's JSON shape, decoded by action *name*) and the embedding
of O_c that the memory head μ reads. ``act_and_embed`` does both for a batch of B episodes at once, so a real
MLLM can serve them with one batched prefill (the embedding comes from that same prefill).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol, runtime_checkable

import torch

from memctrl.memory import MemoryEntry

# EmbodiedBench's response keys (vlm_generation_guide); executable_plan items are {"action_id", "action_name"}.
RESPONSE_KEYS = ("visual_state_description", "reasoning_and_reflection", "language_plan", "executable_plan")


@runtime_checkable
class Backbone(Protocol):
    """What ``MemoryControlEnv`` needs from a frozen agent.

    Attributes:
        embedding_dim: D, the size of the embedding the memory head reads.
        embeds_context: whether the embedding reads the context ``c`` as well as ``(O_c, I)``.
        embeds_action: whether the embedding reads the proposed action ``a`` too (the entry μ decides on).
    """

    embedding_dim: int
    embeds_context: bool
    embeds_action: bool

    def embed(
        self,
        observation: dict[str, Any],
        instruction: str,
        context: Sequence[MemoryEntry] = (),
        action: str | None = None,
        *,
        action_names: Sequence[str] | None = None,
    ) -> torch.Tensor:
        """The ``(D,)`` embedding of one observation under one instruction, given the memory context and the
        proposed action name (which a backbone whose ``embeds_context`` / ``embeds_action`` is false ignores).
        ``act_and_embed`` embeds each observation with the action it proposes. ``action_names`` are the
        episode's (an MLLM prompt that lists them before the observation reads them; others ignore them)."""
        ...

    def act(
        self,
        observation: dict[str, Any],
        instruction: str,
        context: Sequence[MemoryEntry],
        action_names: Sequence[str],
    ) -> str:
        """The raw response text (EmbodiedBench JSON) for one episode; decode it with ``decode_plan``."""
        ...

    def act_and_embed(
        self,
        observations: Sequence[dict[str, Any]],
        instructions: Sequence[str],
        contexts: Sequence[Sequence[MemoryEntry]],
        action_names: Sequence[Sequence[str]],
    ) -> tuple[list[str], torch.Tensor]:
        """Responses for B episodes and their ``(B, D)`` embeddings, from one (batched) forward."""
        ...

    def should_keep(
        self, observation: dict[str, Any], instruction: str, context: Sequence[MemoryEntry]
    ) -> bool:
        """The μ_Simple baseline: the agent itself says whether to keep the current observation."""
        ...

    def should_keep_batch(
        self,
        observations: Sequence[dict[str, Any]],
        instructions: Sequence[str],
        contexts: Sequence[Sequence[MemoryEntry]],
    ) -> list[bool]:
        """``should_keep`` for B episodes (one batched call for a real MLLM). A class that subclasses
        ``Backbone`` inherits this one, which asks episode by episode."""
        return [self.should_keep(o, i, c) for o, i, c in zip(observations, instructions, contexts, strict=True)]

    def reseed(self, seed: int) -> None:
        """Restart the agent's sampling randomness (each gate is evaluated under the same random numbers)."""
        ...
