"""Config validation: every unknown choice or impossible value fails at start-up, naming what would be valid."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from omegaconf import DictConfig, ListConfig, OmegaConf

from memctrl.errors import ConfigError
from memctrl.factories import BACKBONE_KINDS, ENV_KINDS, EXPERT_KINDS
from memctrl.labels import LABEL_RULES
from memctrl.methods import METHODS, STAGES, check_methods, trained_by

LOGGER_BACKENDS = ("csv", "tensorboard", "wandb", "")


def _choice(value: Any, valid: tuple | list, name: str) -> None:
    if value not in valid:
        raise ConfigError(f"{name}={value!r} is not valid; choose one of {list(valid)}")


def offline_heads(cfg: DictConfig) -> list[str]:
    """The heads the offline stage trains: one per label rule in ``expert.labels``."""
    return [name for name in trained_by("offline") if METHODS[name].labels in cfg.expert.labels]


def trains_own_agent(cfg: DictConfig) -> bool:
    """Whether the run trains BabyAI-EB's neural agent first (a ``pretrain:`` block and no other model given).

    Such a run's ``backbone.model`` is ``<output_dir>/agent`` (set here when it is null), where the ``agent``
    stage saves the agent; ``backbone.model=DIR`` runs an agent trained before instead.
    """
    if "pretrain" not in cfg:
        return False
    own = str(Path(cfg.output_dir) / "agent")
    if cfg.backbone.model is None:
        cfg.backbone.model = own
    return cfg.backbone.model == own


def validate_config(cfg: DictConfig) -> None:
    """Raise ``ConfigError`` on any unknown choice or impossible value, naming the valid ones."""
    from losses.reinforce import BASELINES
    from memctrl.envs.babyai import EVAL_EPISODES, SUBSETS

    _choice(cfg.stage, ("all", "agent", *STAGES) if trains_own_agent(cfg) else ("all", *STAGES), "stage")
    stages = ("agent", *STAGES) if trains_own_agent(cfg) else STAGES
    _choice(cfg.restart_stage, (None, *stages), "restart_stage")
    _choice(cfg.env.kind, ENV_KINDS, "env.kind")
    _choice(cfg.backbone.kind, BACKBONE_KINDS, "backbone.kind")
    _choice(cfg.expert.kind, EXPERT_KINDS, "expert.kind")
    _choice(cfg.logger.backend, LOGGER_BACKENDS, "logger.backend")
    babyai = cfg.env.kind == "babyai_eb"
    if cfg.backbone.kind == "planner" and not babyai:
        raise ConfigError(f"backbone=planner reads BabyAI-EB's symbols; with env={cfg.env.kind} use backbone=hf")
    if cfg.expert.kind == "oracle" and not babyai:
        raise ConfigError(f"expert=oracle is BabyAI-EB's; with env={cfg.env.kind} use expert=openai or expert=hf")
    if cfg.backbone.kind == "hf" and not cfg.backbone.model:
        raise ConfigError("backbone=hf needs backbone.model=<hub id or local directory>")
    if cfg.expert.kind == "hf" and not cfg.expert.backbone.model:
        raise ConfigError("expert=hf needs expert.backbone.model=<hub id or local directory>")
    if cfg.expert.kind == "openai" and not (cfg.expert.base_url and cfg.expert.model):
        raise ConfigError("expert=openai needs expert.base_url and expert.model")

    labels = cfg.expert.labels
    if not isinstance(labels, ListConfig | list) or not labels:
        raise ConfigError(f"expert.labels={labels!r} must be a non-empty list of label rules, e.g. "
                          f"'expert.labels=[hindsight]'; valid rules: {list(LABEL_RULES)}")  # fmt: skip
    for rule in labels:
        _choice(rule, LABEL_RULES, "expert.labels[...]")
    if "hindsight" in labels and not babyai:
        raise ConfigError(
            f"expert.labels has hindsight, which needs each view's objects and each action's target; "
            f"env={cfg.env.kind} supplies neither: use expert.labels=[paper]"
        )

    check_methods(list(cfg.eval.methods), babyai=babyai)
    trained = {*offline_heads(cfg), *trained_by("online")}
    for name in cfg.eval.methods:
        if METHODS[name].kind == "head" and name not in trained:
            raise ConfigError(
                f"eval.methods has {name!r}, trained on {METHODS[name].labels} labels, which "
                f"expert.labels={list(labels)} does not train: add {METHODS[name].labels!r} to expert.labels or "
                f"remove {name!r} (and the random controls of it) from eval.methods"
            )
    _choice(cfg.online.init, ("scratch", *offline_heads(cfg)), "online.init")
    _choice(cfg.online.baseline, BASELINES, "online.baseline")
    group, num_envs = cfg.online.group_size, cfg.env.num_envs
    if not isinstance(group, int) or group < 1 or num_envs % group:
        raise ConfigError(f"online.group_size={group!r} must be a positive int dividing env.num_envs={num_envs}")
    if group > 1 and num_envs // group < len(cfg.subsets):
        raise ConfigError(
            f"online.group_size={group} with env.num_envs={num_envs} gives {num_envs // group} groups of envs, "
            f"fewer than the {len(cfg.subsets)} subsets (each group plays one subset): raise env.num_envs to "
            f"{group * len(cfg.subsets)} or more"
        )
    if cfg.online.baseline == "loo" and group < 2:
        raise ConfigError("online.baseline=loo compares rollouts of one episode: set online.group_size >= 2")
    _choice(cfg.collector.backend, ("local", "ray"), "collector.backend")
    if cfg.collector.backend == "ray" and cfg.collector.num_workers > 1 and cfg.collector.sync:
        raise ConfigError("collector.backend=ray with collector.num_workers > 1 needs collector.sync=false")
    if cfg.collector.num_workers < 1:
        raise ConfigError(f"collector.num_workers must be >= 1, got {cfg.collector.num_workers}")

    for subset in cfg.subsets:
        _choice(subset, SUBSETS, "subsets[...]")
    _choice(cfg.eval.split, ("eval", "val") if babyai else ("eval",), "eval.split")
    if babyai and not 1 <= cfg.eval.episodes <= EVAL_EPISODES:
        raise ConfigError(
            f"eval.episodes={cfg.eval.episodes}: each BabyAI-EB eval split holds {EVAL_EPISODES} episodes; "
            f"choose eval.episodes in [1, {EVAL_EPISODES}]"
        )
    for h in [cfg.memory.horizon, *cfg.eval.horizons]:
        if h is not None and (not isinstance(h, int) or h < 1):
            raise ConfigError(f"a horizon must be a positive int or null (unlimited), got {h!r}")
    keys = ["expert.p_random"]
    if cfg.backbone.kind == "planner":
        keys += ["backbone.p_random_action", "backbone.p_hallucinate", "backbone.p_distract"]
    for key in keys:
        value = OmegaConf.select(cfg, key)
        if not 0.0 <= value <= 1.0:
            raise ConfigError(f"{key} must lie in [0, 1], got {value}")
