"""``backbone.kind: planner``: the CPU stand-in for a small MLLM. It is NOT an MLLM.

It exists so that the whole MemCtrl pipeline runs, and learns something real, on a laptop CPU in minutes.
Actions come from ``ContextPlanner`` (``planner_policy.py``): a rule-based planner whose knowledge of the world
is exactly the current observation plus the context it is handed, with configurable imperfections that mimic a
weak model (random skills, hallucinated navigation to objects it has not seen). Embeddings come from
``ObservationEncoder``: a frozen deterministic encoder of the view, the description and the instruction.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import torch

from memctrl.backbones.base import Backbone
from memctrl.envs.babyai.encoder import ObservationEncoder
from memctrl.envs.babyai.planner_policy import ContextPlanner, PlannerConfig
from memctrl.memory import MemoryEntry


class PlannerBackbone(Backbone):
    """The ``Backbone`` protocol over ``ContextPlanner`` + ``ObservationEncoder``.

    Keyword Args:
        embedding_dim: D of the encoder.
        p_random_action: chance per step of a uniformly random skill.
        p_hallucinate: chance per step of navigating to an instruction object the planner has not seen.
        p_distract: added chance of a random skill per context entry showing nothing the instruction names.
        embed_action: the embedding also reads the proposed action (an MLLM's hidden state after its response);
            false: only (O_c, I, c), as at the end of the prompt.
        seed: seeds the planner's imperfections and the encoder's rotation.
    """

    def __init__(
        self,
        *,
        embedding_dim: int = 336,
        p_random_action: float = 0.1,
        p_hallucinate: float = 0.1,
        p_distract: float = 0.0,
        embed_action: bool = True,
        seed: int = 0,
    ) -> None:
        self.planner = ContextPlanner(
            PlannerConfig(
                p_random_action=p_random_action, p_hallucinate=p_hallucinate, p_distract=p_distract, seed=seed
            )
        )
        self.encoder = ObservationEncoder(embedding_dim, seed=seed)
        self.embedding_dim = embedding_dim
        self.embeds_context = True  # the encoder summarises (O_c, I, c), as a prompt-final hidden state does
        self.embeds_action = embed_action

    def embed(
        self,
        observation: dict[str, Any],
        instruction: str,
        context: Sequence[MemoryEntry] = (),
        action: str | None = None,
        *,
        action_names: Sequence[str] | None = None,
    ) -> torch.Tensor:
        return self.encoder(observation, instruction, context, action if self.embeds_action else None)

    def act(
        self,
        observation: dict[str, Any],
        instruction: str,
        context: Sequence[MemoryEntry],
        action_names: Sequence[str],
    ) -> str:
        return json.dumps(self.planner.act(observation, instruction, list(context), list(action_names)))

    def act_and_embed(
        self,
        observations: Sequence[dict[str, Any]],
        instructions: Sequence[str],
        contexts: Sequence[Sequence[MemoryEntry]],
        action_names: Sequence[Sequence[str]],
    ) -> tuple[list[str], torch.Tensor]:
        # No batched forward to share on a CPU rule-based planner: one episode after the other.
        responses, embeddings = [], []
        for o, i, c, names in zip(observations, instructions, contexts, action_names, strict=True):
            response = self.planner.act(o, i, list(c), list(names))
            responses.append(json.dumps(response))
            embeddings.append(self.embed(o, i, c, response["executable_plan"][0]["action_name"]))
        return responses, torch.stack(embeddings)  # (B,), (B, D)

    def should_keep(
        self, observation: dict[str, Any], instruction: str, context: Sequence[MemoryEntry]
    ) -> bool:
        return self.planner.should_keep(observation, instruction, list(context))

    def reseed(self, seed: int) -> None:
        self.planner = ContextPlanner(replace(self.planner.config, seed=seed))
