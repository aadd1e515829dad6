"""Small ``make_*`` factories and config validation for ``memctrl.train`` (sota-implementations style)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from memctrl.backbones import BACKBONE_KINDS
from memctrl.envs.factory import ENV_KINDS

STAGES = ("all", "expert", "offline", "online", "eval")
EXPERT_KINDS = ("oracle", "openai", "hf")
LABELS = ("paper", "hindsight")
LOGGER_BACKENDS = ("csv", "tensorboard", "wandb", "")
METHODS = (
    "none", "complete", "simple", "head_offline", "head_rl", "head_hindsight",
    "random_offline", "random_rl", "random_hindsight", "novelty",
)  # fmt: skip


# Evaluated heads and their directories under <output_dir>/heads.
HEADS = {"head_offline": "offline", "head_rl": "rl", "head_hindsight": "offline_hindsight"}


def _choice(value: Any, valid: tuple, name: str) -> None:
    if value not in valid:
        raise ValueError(f"{name}={value!r} is not valid; choose one of {list(valid)}")


def validate_config(cfg: DictConfig) -> None:
    """Fail at start-up, naming the valid choices, on any unknown choice or impossible value."""
    from losses.reinforce import BASELINES
    from memctrl.envs import SUBSETS
    from memctrl.envs.babyai_eb import EVAL_EPISODES

    _choice(cfg.stage, STAGES, "stage")
    _choice(cfg.env.kind, ENV_KINDS, "env.kind")
    _choice(cfg.backbone.kind, BACKBONE_KINDS, "backbone.kind")
    _choice(cfg.expert.kind, EXPERT_KINDS, "expert.kind")
    _choice(cfg.expert.labels, LABELS, "expert.labels")
    _choice(cfg.logger.backend, LOGGER_BACKENDS, "logger.backend")
    _choice(cfg.online.baseline, BASELINES, "online.baseline")
    _choice(cfg.online.init, ("scratch", "offline", *LABELS), "online.init")
    group, num_envs = cfg.online.group_size, cfg.env.num_envs
    if not isinstance(group, int) or group < 1 or num_envs % group:
        raise ValueError(
            f"online.group_size={group!r} must be a positive int dividing env.num_envs={num_envs}"
        )
    if group > 1 and num_envs // group < len(cfg.subsets):
        raise ValueError(
            f"online.group_size={group} with env.num_envs={num_envs} gives {num_envs // group} groups of envs, "
            f"fewer than the {len(cfg.subsets)} subsets (each group plays one subset): raise env.num_envs to "
            f"{group * len(cfg.subsets)} or more"
        )
    if cfg.online.baseline == "loo" and group < 2:
        raise ValueError("online.baseline=loo compares rollouts of one episode: set online.group_size >= 2")
    if cfg.online.init in LABELS and cfg.online.init != cfg.expert.labels and not cfg.offline.compare_labels:
        raise ValueError(
            f"online.init={cfg.online.init} starts from the head trained on {cfg.online.init} labels, which only "
            f"offline.compare_labels=true trains when expert.labels={cfg.expert.labels}; set one of them"
        )
    _choice(cfg.collector.backend, ("local", "ray"), "collector.backend")
    if cfg.collector.backend == "ray" and cfg.collector.num_workers > 1 and cfg.collector.sync:
        raise ValueError("collector.backend=ray with collector.num_workers > 1 needs collector.sync=false")
    if cfg.collector.num_workers < 1:
        raise ValueError(f"collector.num_workers must be >= 1, got {cfg.collector.num_workers}")
    _choice(cfg.restart_stage, (None, "expert", "offline", "online", "eval"), "restart_stage")
    for subset in cfg.subsets:
        _choice(subset, SUBSETS, "subsets[...]")
    for method in cfg.eval.methods:
        _choice(method, METHODS, "eval.methods[...]")
    _choice(cfg.eval.split, ("eval", "val") if cfg.env.kind == "babyai_eb" else ("eval",), "eval.split")
    if cfg.env.kind == "babyai_eb" and not 1 <= cfg.eval.episodes <= EVAL_EPISODES:
        raise ValueError(
            f"eval.episodes={cfg.eval.episodes}: each BabyAI-EB eval split holds {EVAL_EPISODES} episodes; "
            f"choose eval.episodes in [1, {EVAL_EPISODES}]"
        )
    for h in [cfg.memory.horizon, *cfg.eval.horizons]:
        if h is not None and (not isinstance(h, int) or h < 1):
            raise ValueError(f"a horizon must be a positive int or null (unlimited), got {h!r}")
    if cfg.backbone.kind == "hf" and not cfg.backbone.model:
        raise ValueError("backbone.kind=hf needs backbone.model=<hub id or local directory>")
    if cfg.backbone.kind == "hf" and cfg.env.kind == "babyai_eb" and not cfg.env.render:
        raise ValueError(
            "backbone.kind=hf reads images: set env.render=true (BabyAI-EB renders head_rgb only then)"
        )
    for key in (
        "expert.p_random",
        "backbone.p_random_action",
        "backbone.p_hallucinate",
        "backbone.p_distract",
    ):
        value = OmegaConf.select(cfg, key)
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"{key} must lie in [0, 1], got {value}")


def make_logger(cfg: DictConfig, output_dir: Path) -> Any:
    """torchrl's logger for ``logger.backend`` under ``<output_dir>/logs``; ``None`` when the backend is ""."""
    if cfg.logger.backend == "":
        return None
    from torchrl.record.loggers import get_logger

    try:
        return get_logger(
            cfg.logger.backend,
            logger_name=str(output_dir / "logs"),
            experiment_name="memctrl",
            wandb_kwargs={
                "project": cfg.logger.project,
                "save_dir": str(output_dir / "logs"),
                "offline": True,
            },
        )
    except ImportError as err:
        raise ImportError(
            f"logger.backend={cfg.logger.backend!r} needs its package: pip install -e '.[{cfg.logger.backend}]' "
            f'(or logger.backend=csv / logger.backend="")'
        ) from err


def log_metrics(logger: Any, metrics: dict[str, float], step: int) -> None:
    if logger is not None:
        for name, value in metrics.items():
            logger.log_scalar(name, float(value), step=step)


def make_expert(cfg: DictConfig, output_dir: Path, *, seed: int) -> Any:
    """The labelling expert of ``expert.kind``, with the configured failure rate seeded by ``seed``."""
    from collectors.expert import FallibleExpert
    from memctrl.experts import make_expert as make_base_expert

    return FallibleExpert(make_base_expert(cfg.expert, output_dir=output_dir), p_random=cfg.expert.p_random,
                          seed=seed)  # fmt: skip


def make_method_gate(
    cfg: DictConfig, method: str, *, embedding_dim: int, keep_rate: float | None = None
) -> Any:
    """The policy that evaluation method ``method`` (one of ``METHODS``) runs: a saved head from
    ``<output_dir>/heads``, ``random`` at ``keep_rate`` (the copied head's keep rate), or a baseline gate."""
    from memctrl.gates import make_gate
    from memctrl.heads import MemoryHead

    if method in HEADS:
        head = MemoryHead.from_pretrained(Path(cfg.output_dir) / "heads" / HEADS[method])
        head.check_backbone(embedding_dim)
        return make_gate("head", head=head)
    if method.startswith("random_"):
        return make_gate("random", keep_rate=keep_rate, seed=cfg.seed)
    return make_gate(method, novelty_threshold=cfg.eval.novelty_threshold)
