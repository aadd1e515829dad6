"""Frozen agents ("backbones"): the ``Backbone`` protocol, ``hf`` (any Hugging Face MLLM), its prompts and the
decoder by action name. The CPU stand-in (the planner) is BabyAI-EB's and lives in ``memctrl.envs.babyai``;
``memctrl.factories.make_backbone`` builds either."""

from __future__ import annotations

from memctrl.backbones.base import Backbone
from memctrl.backbones.decoding import decode_plan

__all__ = ["Backbone", "decode_plan"]
