"""Config validation: every unknown choice or impossible value fails at start-up, naming what would be valid."""

from __future__ import annotations

from typing import Any

from omegaconf import DictConfig, ListConfig, OmegaConf

from memctrl.branching import BRANCHES
from memctrl.envs.memory_env import CONTROL_LOOPS
from memctrl.errors import ConfigError
from memctrl.factories import BACKBONE_KINDS, ENV_KINDS, EXPERT_KINDS
from memctrl.labels import LABEL_RULES
from memctrl.methods import METHODS, ONLINE_ALGORITHMS, available_methods, check_methods
from memctrl.stages import STAGES, offline_heads, pipeline_stages, stage_heads, trains_own_agent

LOGGER_BACKENDS = ("csv", "tensorboard", "wandb", "")
WEIGHTINGS = ("priority", "loss")
# `subsets=all`: EmbodiedBench's six subsets, which its headline average covers; the paper reports five. The paper's
# five come first, in the default's order, so each keeps the seeds (and numbers) it has in a five-subset run.
ALL_SUBSETS = ("base", "common_sense", "complex_instruction", "spatial", "long_horizon", "visual_appearance")


def _choice(value: Any, valid: tuple | list, name: str) -> None:
    if value not in valid:
        raise ConfigError(f"{name}={value!r} is not valid; choose one of {list(valid)}")


def eval_methods(cfg: DictConfig) -> list[str]:
    """``eval.methods`` as a list: ``auto`` is every method this run's stages make (the controls, the rule gates
    this env supports, each trained head and its random controls: ``methods.available_methods``); a written list is
    taken as it is, strictly."""
    if cfg.eval.methods != "auto":
        return list(cfg.eval.methods)
    trained = {name for stage in STAGES for name in stage_heads(cfg, stage)}
    return available_methods(trained, babyai=cfg.env.kind == "babyai_eb")


def resolve_methods(cfg: DictConfig) -> DictConfig:
    """``cfg`` with ``eval.methods: auto`` replaced by the list it stands for (``train`` and ``evaluate`` call it,
    so ``config.yaml`` records what was evaluated)."""
    cfg.eval.methods = eval_methods(cfg)
    return cfg


def subset_names(cfg: DictConfig) -> list[str]:
    """``subsets`` as a list: ``all`` is :data:`ALL_SUBSETS`; a written list is taken as it is."""
    if isinstance(cfg.subsets, str):
        if cfg.subsets != "all":
            raise ConfigError(f"subsets={cfg.subsets!r} is not valid; choose all (EmbodiedBench's six: "
                              f"{list(ALL_SUBSETS)}) or a list, e.g. 'subsets=[base,long_horizon]'")  # fmt: skip
        return list(ALL_SUBSETS)
    return list(cfg.subsets)


def resolve_subsets(cfg: DictConfig) -> DictConfig:
    """``cfg`` with ``subsets: all`` replaced by the list it stands for (``train`` and ``evaluate`` call it, so every
    stage records, and ``config.yaml`` holds, the subsets themselves)."""
    cfg.subsets = subset_names(cfg)
    return cfg


def restart_stages(cfg: DictConfig) -> list[str]:
    """The stages ``restart_stage`` names: none, one (``restart_stage=online``) or several
    (``'restart_stage=[expert,online]'``)."""
    value = cfg.restart_stage
    if value is None:
        return []
    return [value] if isinstance(value, str) else list(value)


def validate_config(cfg: DictConfig) -> None:
    """Raise ``ConfigError`` on any unknown choice or impossible value, naming the valid ones."""
    from losses.reinforce import BASELINES
    from memctrl.envs.babyai import EVAL_EPISODES, SUBSETS
    from memctrl.envs.embodiedbench_base import EVAL_SETS

    stages = pipeline_stages(cfg)
    _choice(cfg.stage, ("all", *stages), "stage")
    for name in restart_stages(cfg):
        _choice(name, stages, "restart_stage")
    _choice(cfg.env.kind, ENV_KINDS, "env.kind")
    _choice(cfg.env.loop, CONTROL_LOOPS, "env.loop")
    _choice(cfg.backbone.kind, BACKBONE_KINDS, "backbone.kind")
    _choice(cfg.expert.kind, EXPERT_KINDS, "expert.kind")
    _choice(cfg.logger.backend, LOGGER_BACKENDS, "logger.backend")
    babyai = cfg.env.kind == "babyai_eb"
    subsets, valid_subsets = subset_names(cfg), SUBSETS if babyai else EVAL_SETS
    for subset in subsets:
        if subset not in valid_subsets:
            hint = "; subsets=all (EmbodiedBench's six) needs env=eb_alfred or env=eb_habitat" if babyai else ""
            raise ConfigError(f"subsets has {subset!r}, which env={cfg.env.kind} does not have; valid: "
                              f"{list(valid_subsets)}{hint}")  # fmt: skip
    if len(set(subsets)) < len(subsets):
        raise ConfigError(f"subsets={subsets} names a subset twice; name each once")
    if not babyai and not isinstance(cfg.env.train_on_eval, bool):
        raise ConfigError(f"env.train_on_eval must be true (the paper's protocol: heads train on the eval episodes) "
                          f"or false (on episodes no eval subset holds), got {cfg.env.train_on_eval!r}")  # fmt: skip
    if cfg.backbone.kind == "planner" and not babyai:
        raise ConfigError(f"backbone=planner reads BabyAI-EB's symbols; with env={cfg.env.kind} use backbone=hf")
    if cfg.expert.kind == "oracle" and not babyai:
        raise ConfigError(f"expert=oracle is BabyAI-EB's; with env={cfg.env.kind} use expert=openai or expert=hf")
    if cfg.backbone.kind == "hf" and not cfg.backbone.model and not trains_own_agent(cfg):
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

    methods = eval_methods(cfg)
    check_methods(methods, babyai=babyai)
    _choice(cfg.online.algorithm, ONLINE_ALGORITHMS, "online.algorithm")
    _validate_counterfactual(cfg, babyai)
    trained = {name for stage in STAGES for name in stage_heads(cfg, stage)}
    for name in methods:
        method = METHODS[name]
        if method.kind != "head" or name in trained:
            continue
        if method.stage == "offline":
            raise ConfigError(
                f"eval.methods has {name!r}, trained on {method.labels} labels, which "
                f"expert.labels={list(labels)} does not train: add {method.labels!r} to expert.labels or "
                f"remove {name!r} (and the random controls of it) from eval.methods"
            )
        if method.stage == "counterfactual":
            fix = "set counterfactual.episodes_per_subset > 0"
        else:
            fix = f"set online.algorithm={method.algorithm} (it is {cfg.online.algorithm})"
        raise ConfigError(f"eval.methods has {name!r}, which this config does not train: {fix}, or remove {name!r} "
                          f"(and the random controls of it) from eval.methods")  # fmt: skip
    _choice(cfg.online.init, ("scratch", *offline_heads(cfg)), "online.init")
    _choice(cfg.online.baseline, BASELINES, "online.baseline")
    group, num_envs = cfg.online.group_size, cfg.env.num_envs
    if not isinstance(group, int) or group < 1 or num_envs % group:
        raise ConfigError(f"online.group_size={group!r} must be a positive int dividing env.num_envs={num_envs}")
    if group > 1 and num_envs // group < len(subsets):
        raise ConfigError(
            f"online.group_size={group} with env.num_envs={num_envs} gives {num_envs // group} groups of envs, "
            f"fewer than the {len(subsets)} subsets (each group plays one subset): raise env.num_envs to "
            f"{group * len(subsets)} or more"
        )
    if cfg.online.baseline == "loo" and group < 2:
        raise ConfigError("online.baseline=loo compares rollouts of one episode: set online.group_size >= 2")
    _choice(cfg.collector.backend, ("local", "ray"), "collector.backend")
    if cfg.collector.backend == "ray" and cfg.collector.num_workers > 1 and cfg.collector.sync:
        raise ConfigError("collector.backend=ray with collector.num_workers > 1 needs collector.sync=false")
    if cfg.collector.num_workers < 1:
        raise ConfigError(f"collector.num_workers must be >= 1, got {cfg.collector.num_workers}")

    _choice(cfg.eval.split, ("eval", "val") if babyai else ("eval",), "eval.split")
    if babyai and not 1 <= cfg.eval.episodes <= EVAL_EPISODES:
        raise ConfigError(
            f"eval.episodes={cfg.eval.episodes}: each BabyAI-EB eval split holds {EVAL_EPISODES} episodes; "
            f"choose eval.episodes in [1, {EVAL_EPISODES}]"
        )
    swept = cfg.eval.sweep_methods
    if swept is not None and cfg.eval.horizons:  # checked where a sweep runs
        for name in swept:
            if name not in methods:
                raise ConfigError(f"eval.sweep_methods has {name!r}, which eval.methods does not evaluate; valid: "
                                  f"a subset of eval.methods={methods}")  # fmt: skip
            copies = METHODS[name].copies
            if copies is not None and copies not in swept:
                raise ConfigError(f"eval.sweep_methods has {name!r}, which plays at {copies!r}'s keep rate: add "
                                  f"{copies!r} to eval.sweep_methods or remove {name!r}")  # fmt: skip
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


def _validate_counterfactual(cfg: DictConfig, babyai: bool) -> None:
    """The ``counterfactual:`` block, and ``online.algorithm=counterfactual``'s needs."""
    block = cfg.counterfactual
    n = block.episodes_per_subset
    if not isinstance(n, int) or n < 0:
        raise ConfigError(f"counterfactual.episodes_per_subset must be an int >= 0 (0 = off), got {n!r}")
    if cfg.online.algorithm == "counterfactual" and n == 0:
        raise ConfigError("online.algorithm=counterfactual collects counterfactual.episodes_per_subset branched "
                          "episodes per subset each round: set it > 0")  # fmt: skip
    if cfg.online.algorithm == "counterfactual" and cfg.online.init != "scratch":
        raise ConfigError(f"online.algorithm=counterfactual trains head_cpi from scratch; online.init="
                          f"{cfg.online.init!r} is REINFORCE's: set online.init=scratch")  # fmt: skip
    if n > 0 and not babyai:
        raise ConfigError(
            f"counterfactual labels replay each episode with one keep decision flipped, which needs an env that "
            f"replays exactly (BabyAI-EB); env={cfg.env.kind} is a live simulator: set "
            f"counterfactual.episodes_per_subset=0 and online.algorithm=reinforce"
        )
    _choice(block.branch, BRANCHES, "counterfactual.branch")
    _choice(block.weighting, WEIGHTINGS, "counterfactual.weighting")
    if not 0.0 <= block.behaviour_rate <= 1.0:
        raise ConfigError(f"counterfactual.behaviour_rate must lie in [0, 1], got {block.behaviour_rate}")
    if block.zero_weight < 0:
        raise ConfigError(f"counterfactual.zero_weight must be >= 0, got {block.zero_weight}")
    if not isinstance(block.rounds, int) or block.rounds < 1:
        raise ConfigError(f"counterfactual.rounds must be an int >= 1, got {block.rounds!r}")
    from memctrl.envs.babyai import EVAL_EPISODES

    rounds_eval = block.round_eval_episodes
    if not isinstance(rounds_eval, int) or not 0 <= rounds_eval <= EVAL_EPISODES:
        raise ConfigError(f"counterfactual.round_eval_episodes must be an int in [0, {EVAL_EPISODES}] (val episodes "
                          f"per subset; 0 = off), got {rounds_eval!r}")  # fmt: skip
