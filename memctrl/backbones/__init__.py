"""Frozen agents ("backbones"): ``planner`` (the CPU stand-in) and ``hf`` (any Hugging Face MLLM)."""

from __future__ import annotations

from typing import Any

from memctrl.backbones.base import Backbone
from memctrl.backbones.decoding import decode_plan

BACKBONE_KINDS = ("planner", "hf")


def make_backbone(cfg: Any) -> Backbone:
    """Build the frozen agent named by ``cfg.kind`` (one explicit branch per kind)."""
    if cfg.kind == "planner":
        from memctrl.backbones.planner import PlannerBackbone

        return PlannerBackbone(
            embedding_dim=cfg.embedding_dim,
            p_random_action=cfg.p_random_action,
            p_hallucinate=cfg.p_hallucinate,
            p_distract=cfg.p_distract,
            embed_action=cfg.embed_action,
            seed=cfg.seed,
        )
    if cfg.kind == "hf":
        from memctrl.backbones.hf import HFBackbone

        return HFBackbone.from_config(cfg)
    raise ValueError(f"backbone.kind={cfg.kind!r} is not one of {BACKBONE_KINDS}")


__all__ = ["BACKBONE_KINDS", "Backbone", "decode_plan", "make_backbone"]
