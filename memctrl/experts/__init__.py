"""Experts for μ_Expert's offline labels, selected by ``expert.kind`` (built by ``memctrl.factories.make_expert``).

* ``oracle``: BabyAI-EB's privileged planner (``memctrl.envs.OracleExpert``), the CPU default;
* ``openai``: any OpenAI-compatible chat-completions endpoint (GPT-4o as in the paper), ``OpenAIExpert``;
* ``hf``: a larger local Hugging Face MLLM through the backbone code, ``HFExpert``.

Each has ``reset(env)``, ``act(env) -> str`` (the next action name; ``""`` when the model gave none, which the env
counts as an invalid action) and ``update(info)``.
"""

from __future__ import annotations

from memctrl.experts.api import APIRequestError, OpenAIExpert
from memctrl.experts.base import INVALID_ACTION, Expert, PlanningExpert
from memctrl.experts.budget import RequestBudgetExceeded
from memctrl.experts.hf import HFExpert

__all__ = [
    "INVALID_ACTION",
    "APIRequestError",
    "Expert",
    "HFExpert",
    "OpenAIExpert",
    "PlanningExpert",
    "RequestBudgetExceeded",
]
