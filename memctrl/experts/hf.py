"""``expert.kind: hf``: a larger local Hugging Face MLLM as the expert, through the backbone code.

The expert is any object with the ``Backbone`` protocol's ``act`` (in practice
``memctrl.backbones.hf.HFBackbone``): it answers in EmbodiedBench JSON and ``PlanningExpert`` decodes the plan by
action name and executes it the way EmbodiedBench's evaluator does. The expert's prompt context is its whole
episode history (EmbodiedBench's unbounded action history); no memory head gates it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch

from memctrl.backbones.base import Backbone
from memctrl.experts.base import PlanningExpert
from memctrl.memory import MemoryEntry


class HFExpert(PlanningExpert):
    """A frozen local MLLM as the expert.

    Args:
        backbone: the expert model; only its ``act`` is used.

    Examples:
        >>> from memctrl.backbones import make_backbone
        >>> expert = HFExpert(make_backbone(cfg.expert.backbone))  # doctest: +SKIP
    """

    def __init__(self, backbone: Backbone) -> None:
        super().__init__()
        self.backbone = backbone

    def respond(
        self,
        observation: dict[str, Any],
        instruction: str,
        history: Sequence[MemoryEntry],
        action_names: Sequence[str],
    ) -> str:
        with torch.inference_mode():  # the expert is frozen, like every backbone
            return self.backbone.act(observation, instruction, list(history), list(action_names))
