"""Small ``make_*`` factories for the entry points (sota-implementations style): one explicit branch per kind.

This is the only module that knows every kind of backbone, env and expert, so the library below it (backbones,
envs, experts, collectors, losses) never imports a sibling to build one: the import graph has no cycle.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal

from omegaconf import DictConfig

from memctrl.backbones.base import Backbone
from memctrl.envs.memory_env import MemoryControlEnv
from memctrl.errors import ConfigError, MissingDependencyError
from memctrl.rundir import RunDir

BACKBONE_KINDS = ("planner", "hf")
ENV_KINDS = ("babyai_eb", "eb_alfred", "eb_habitat")
EXPERT_KINDS = ("oracle", "openai", "hf")


def make_backbone(cfg: Any) -> Backbone:
    """The frozen agent of the ``backbone:`` block's ``kind``."""
    if cfg.kind == "planner":
        from memctrl.envs.babyai.planner import PlannerBackbone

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

        try:
            return HFBackbone.from_config(cfg)
        except (ValueError, OSError) as err:  # a bad option, or a model that cannot be found or read
            raise ConfigError(f"backbone=hf with backbone.model={cfg.model!r}: {err}") from err
    raise ValueError(f"backbone.kind={cfg.kind!r} is not one of {list(BACKBONE_KINDS)}")


def needs_images(cfg: DictConfig) -> bool:
    """Whether the run's agent or expert reads pixels (an MLLM), so BabyAI-EB must render ``head_rgb``."""
    return cfg.backbone.kind == "hf" or cfg.expert.kind != "oracle"


def make_embodied_env(cfg: Any, *, eval_set: str, split: str, render: bool = False) -> Any:
    """One embodied env for subset ``eval_set`` of ``split`` from the ``env:`` block; ``render``: BabyAI-EB draws
    ``head_rgb`` (EmbodiedBench's simulators always do). On an EmbodiedBench env, ``env.train_on_eval`` (the
    paper's protocol) makes the train split play the eval episodes."""
    if cfg.kind == "babyai_eb":
        from memctrl.envs.babyai import BabyAIEBEnv

        return BabyAIEBEnv(eval_set=eval_set, split=split, seed=cfg.seed, resolution=cfg.resolution, render=render)
    if cfg.kind in ("eb_alfred", "eb_habitat"):
        from memctrl.envs.embodiedbench import make_embodiedbench_env

        split = "eval" if split == "train" and cfg.train_on_eval else split
        return make_embodiedbench_env(cfg.kind, eval_set=eval_set, split=split, resolution=cfg.resolution,
                                      empty_plan=cfg.empty_plan, step_retries=cfg.step_retries,
                                      retry_delay_s=cfg.retry_delay_s)  # fmt: skip
    raise ValueError(f"env.kind={cfg.kind!r} is not one of {list(ENV_KINDS)}")


def make_memory_env(
    cfg: DictConfig,
    *,
    backbone: Backbone | None = None,
    eval_set: str | Sequence[str],
    split: str,
    episodes: Literal["sequential", "random"] | None = None,
    group_size: int = 1,
    ask_agent_keep: bool = False,
    text_observation: bool = True,
    num_envs: int | None = None,
    seed: int | None = None,
    render: bool | None = None,
    wrap: Callable[[Any], Any] | None = None,
) -> MemoryControlEnv:
    """``MemoryControlEnv`` from a composed config (``env``, ``backbone``, ``memory``, ``reward``); ``env.loop``
    says when the agent is asked for a plan (``MemoryControlEnv``'s ``loop``).

    Args:
        cfg: the run's config.

    Keyword Args:
        backbone: the frozen agent (built from ``cfg.backbone`` when ``None``).
        eval_set: the subset, or a list that spreads the sub-episodes over several subsets, round-robin by block
            of ``group_size``.
        split: ``"train"``, ``"val"`` or ``"eval"``.
        episodes: the episode order; ``None`` is random on train, sequential otherwise.
        group_size, ask_agent_keep, text_observation: ``MemoryControlEnv``'s arguments.
        num_envs: sub-episodes (default ``cfg.env.num_envs``).
        seed: the episode-order seed (default ``cfg.seed``).
        render: BabyAI-EB draws ``head_rgb`` (default: when the agent or expert reads pixels).
        wrap: applied to each embodied env (e.g. a recorder).
    """
    eval_sets = [eval_set] if isinstance(eval_set, str) else list(eval_set)
    num_envs = num_envs or cfg.env.num_envs
    render = needs_images(cfg) if render is None else render
    envs = [
        make_embodied_env(cfg.env, eval_set=eval_sets[k // group_size % len(eval_sets)], split=split, render=render)
        for k in range(num_envs)
    ]
    if wrap is not None:
        envs = [wrap(env) for env in envs]
    return MemoryControlEnv(
        envs,
        backbone if backbone is not None else make_backbone(cfg.backbone),
        horizon=cfg.memory.horizon,
        episodes=episodes or ("random" if split == "train" else "sequential"),
        group_size=group_size,
        memory_rule=cfg.env.memory_rule,
        ask_agent_keep=ask_agent_keep,
        text_observation=text_observation,
        success_weight=cfg.reward.success_weight,
        valid_weight=cfg.reward.valid_weight,
        valid_offset=cfg.reward.valid_offset,
        loop=cfg.env.loop,
        seed=cfg.seed if seed is None else seed,
    )


def make_expert(cfg: DictConfig, run: RunDir, *, seed: int) -> Any:
    """The labelling expert of ``expert.kind``, failing at ``expert.p_random`` (seeded by ``seed``); an API expert
    caches its answers in ``expert.cache_dir`` or else the run's ``expert/cache``, and counts its HTTP requests
    against one budget per run in ``expert/requests.json``."""
    from memctrl.experts.base import FallibleExpert

    expert = cfg.expert
    if expert.kind == "oracle":
        from memctrl.envs.babyai import OracleExpert

        base = OracleExpert()  # deterministic; the failures come from FallibleExpert
    elif expert.kind == "openai":
        from memctrl.experts.api import OpenAIExpert

        base = OpenAIExpert(
            base_url=expert.base_url,
            model=expert.model,
            cache_dir=expert.cache_dir or run.expert_cache,
            budget_path=run.expert_requests,
            max_response_bytes=expert.max_response_bytes,
            api_key_env=expert.api_key_env,
            max_requests=expert.max_requests,
            timeout_s=expert.timeout_s,
            max_retries=expert.max_retries,
            temperature=expert.temperature,
            max_tokens=expert.max_tokens,
            eb_prompt=cfg.env.kind if cfg.env.kind in ("eb_alfred", "eb_habitat") else None,  # EB's own prompt
        )
    elif expert.kind == "hf":
        from memctrl.experts.hf import HFExpert

        base = HFExpert(make_backbone(expert.backbone))
    else:
        raise ValueError(f"expert.kind={expert.kind!r} is not one of {list(EXPERT_KINDS)}")
    return FallibleExpert(base, p_random=expert.p_random, seed=seed)


def make_logger(cfg: DictConfig, logs: Path) -> Any:
    """torchrl's logger for ``logger.backend`` in ``logs`` (the run's ``logs/``); ``None`` when the backend is ""."""
    if cfg.logger.backend == "":
        return None
    from torchrl.record.loggers import get_logger

    try:
        return get_logger(
            cfg.logger.backend,
            logger_name=str(logs),
            experiment_name="memctrl",
            wandb_kwargs={"project": cfg.logger.project, "save_dir": str(logs), "offline": True},
        )
    except ImportError as err:
        raise MissingDependencyError(
            f"logger.backend={cfg.logger.backend!r} needs its package: pip install 'memctrl[{cfg.logger.backend}]' "
            f'(or logger.backend=csv / logger.backend="")'
        ) from err


def log_metrics(logger: Any, metrics: dict[str, float], step: int) -> None:
    if logger is not None:
        for name, value in metrics.items():
            logger.log_scalar(name, float(value), step=step)


def make_method_gate(cfg: DictConfig, method: str, *, embedding_dim: int, keep_rate: float | None = None) -> Any:
    """The policy that evaluation method ``method`` runs: its saved head from ``<output_dir>/heads/<method>``,
    a random control at ``keep_rate`` (the copied head's), or a rule gate."""
    from memctrl.checkpoint import CheckpointError
    from memctrl.gates import make_gate
    from memctrl.heads import MemoryHead
    from memctrl.methods import METHODS

    spec = METHODS[method]
    if spec.kind == "head":
        try:
            head = MemoryHead.from_pretrained(RunDir(cfg.output_dir).head(method))
        except CheckpointError as err:
            raise CheckpointError(f"{err}. To train it again, rerun with restart_stage={spec.stage}") from err
        head.check_backbone(embedding_dim)
        return make_gate("head", head=head)
    if spec.gate in ("random", "random_first"):
        return make_gate(spec.gate, keep_rate=keep_rate, seed=cfg.seed)
    return make_gate(spec.gate, novelty_threshold=cfg.eval.novelty_threshold)
