"""A small image-text-to-text agent that MemCtrl trains itself (issue 15): a tiny LLaVA, a word-level tokenizer
over BabyAI-EB's language, behaviour cloning on a context-limited teacher, and the plain loop that measures its
competence. The saved agent is an ordinary ``save_pretrained`` checkpoint for ``HFBackbone``."""

from __future__ import annotations

from memctrl.agent.pretrain import agent_backbone_kwargs, is_finished, pretrain

__all__ = ["agent_backbone_kwargs", "is_finished", "pretrain"]
