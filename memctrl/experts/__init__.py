"""Experts for μ_Expert's offline labels, selected by ``expert.kind``.

* ``oracle``: BabyAI-EB's privileged planner (``memctrl.envs.OracleExpert``), the CPU default;
* ``openai``: any OpenAI-compatible chat-completions endpoint (GPT-4o as in the paper), ``OpenAIExpert``;
* ``hf``: a larger local Hugging Face MLLM through the backbone code, ``HFExpert``.

Each has ``reset(env)``, ``act(env) -> str`` (the next action name; ``""`` when the model gave none, which the env
counts as an invalid action) and ``update(info)``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from memctrl.experts.api import APIRequestError, OpenAIExpert, RequestBudgetExceeded
from memctrl.experts.base import INVALID_ACTION, Expert, PlanningExpert
from memctrl.experts.hf import HFExpert

EXPERT_KINDS = ("oracle", "openai", "hf")


def make_expert(cfg: Any, *, output_dir: str | Path | None = None) -> Expert:
    """Build the expert named by ``cfg.kind`` from the ``expert:`` config block.

    Args:
        cfg: the ``expert:`` block. ``oracle`` reads nothing; ``openai`` reads ``base_url``, ``model``,
            ``api_key_env``, ``max_requests``, ``timeout_s``, ``cache_dir`` and, if present, ``max_retries``,
            ``retry_base_delay_s``, ``temperature``, ``max_tokens``; ``hf`` reads ``backbone`` (a backbone block
            with ``kind: hf``).

    Keyword Args:
        output_dir: the run's output folder; ``openai``'s cache goes to ``<output_dir>/expert/cache`` when
            ``cfg.cache_dir`` is null.
    """
    kind = cfg.get("kind")
    if kind == "oracle":
        from memctrl.envs import OracleExpert

        return OracleExpert()  # deterministic; expert.p_random failures are added by the collector
    if kind == "openai":
        missing = [key for key in ("base_url", "model") if not cfg.get(key)]
        if missing:
            raise ValueError(f"expert.kind=openai needs {['expert.' + key for key in missing]} to be set")
        cache_dir = cfg.get("cache_dir") or (
            Path(output_dir, "expert", "cache") if output_dir is not None else None
        )
        if cache_dir is None:
            raise ValueError(
                "expert.cache_dir is null and make_expert got no output_dir to put the cache under"
            )
        return OpenAIExpert(
            base_url=cfg["base_url"],
            model=cfg["model"],
            cache_dir=cache_dir,
            api_key_env=cfg.get("api_key_env") or "",
            max_requests=cfg.get("max_requests", 1000),
            timeout_s=cfg.get("timeout_s", 60.0),
            max_retries=cfg.get("max_retries", 5),
            retry_base_delay_s=cfg.get("retry_base_delay_s", 1.0),
            temperature=cfg.get("temperature", 0.0),
            max_tokens=cfg.get("max_tokens", 2048),
        )
    if kind == "hf":
        if cfg.get("backbone") is None:
            raise ValueError(
                "expert.kind=hf needs an expert.backbone block: a backbone config with kind: hf and the expert "
                "model (see configs/recipes/eb_*.yaml)"
            )
        from memctrl.backbones import make_backbone

        return HFExpert(make_backbone(cfg["backbone"]))
    raise ValueError(f"expert.kind={kind!r} is not one of {EXPERT_KINDS}")


__all__ = [
    "EXPERT_KINDS",
    "INVALID_ACTION",
    "APIRequestError",
    "Expert",
    "HFExpert",
    "OpenAIExpert",
    "PlanningExpert",
    "RequestBudgetExceeded",
    "make_expert",
]
