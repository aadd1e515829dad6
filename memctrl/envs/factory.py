"""Build the embodied env named by ``env.kind``: BabyAI-EB here, EmbodiedBench's simulators where installed."""

from __future__ import annotations

from typing import Any

ENV_KINDS = ("babyai_eb", "eb_alfred", "eb_habitat")


def make_embodied_env(cfg: Any, *, eval_set: str, split: str) -> Any:
    """One embodied env for ``eval_set`` / ``split`` from the ``env:`` config block."""
    if cfg.kind == "babyai_eb":
        from memctrl.envs.babyai_eb import BabyAIEBEnv

        return BabyAIEBEnv(
            eval_set=eval_set, split=split, seed=cfg.seed, resolution=cfg.resolution, render=cfg.render
        )
    if cfg.kind in ("eb_alfred", "eb_habitat"):
        from memctrl.envs.embodiedbench import make_embodiedbench_env

        return make_embodiedbench_env(cfg.kind, eval_set=eval_set, split=split, resolution=cfg.resolution)
    raise ValueError(f"env.kind={cfg.kind!r} is not one of {ENV_KINDS}")
