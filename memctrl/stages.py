"""The stage table: every stage of a run, as one entry each, and what each stage runs.

A :class:`Stage` says everything the pipeline needs to know about a stage: its name, whether this config runs it,
the heads it makes, the config keys its artifacts depend on, the artifacts of earlier stages it reads, the files it
writes (what ``restart_stage`` discards and what ``state.json`` records, with sizes and hashes, when it finishes)
and the function that runs it (``memctrl.pipeline``). ``memctrl.train.train`` is a loop over :data:`STAGES`; adding a stage is adding an
entry (``register``), as ``tests/test_train.py`` shows with a toy one.

Stages, in order: ``agent`` (an own-agent run trains BabyAI-EB's neural agent first), ``expert`` (the expert's
labelled steps), ``offline`` (BCE heads), ``counterfactual`` (when on), ``online`` (REINFORCE, or counterfactual
policy iteration) and ``eval``. Paths come from :class:`memctrl.rundir.RunDir`.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from memctrl import pipeline
from memctrl.methods import METHODS, trained_by
from memctrl.rundir import RunDir, config_values, local_model_dir

# The config keys the counterfactual labels depend on ("-key" leaves a key of a block out).
_COUNTERFACTUAL_KEYS = ("seed", "subsets", "backbone", "env", "-env.num_envs", "memory", "reward", "offline",
                        "counterfactual")  # fmt: skip
_ONLINE_KEYS = ("seed", "subsets", "backbone", "env", "memory", "reward", "online", "offline.hidden_dim",
                "collector.num_workers", "collector.backend", "collector.sync")  # fmt: skip


@dataclass(frozen=True)
class Stage:
    """One stage of a run.

    Attributes:
        name: what ``stage=`` and ``restart_stage=`` call it.
        run: ``run(cfg, backbone, run_dir, logger)``; returns the results (only ``eval`` has any).
        keys: ``keys(cfg)``, the config keys its artifacts depend on (``"-key"`` leaves a key of a block out).
        heads: ``heads(cfg)``, the heads it makes (``memctrl.methods`` names).
        inputs: ``inputs(cfg, run_dir)``, the artifacts of earlier stages it reads, by name: their hashes are
            recorded when it finishes, and a finished stage whose inputs changed is run again.
        files: ``files(cfg, run_dir)``, what it writes: ``restart_stage`` discards these, and when it finishes the
            size and hash of every file under them is recorded and checked before any later read.
        enabled: ``enabled(cfg)``, whether this config runs it.
        backbone: whether it needs the frozen agent built first.
        cached: it runs every time and caches its own work under keys of its own (``eval``): nothing recorded.
    """

    name: str
    run: Callable[[DictConfig, Any, RunDir, Any], Any]
    keys: Callable[[DictConfig], tuple[str, ...]]
    heads: Callable[[DictConfig], list[str]] = field(default=lambda cfg: [])
    inputs: Callable[[DictConfig, RunDir], dict[str, Path]] = field(default=lambda cfg, run: {})
    files: Callable[[DictConfig, RunDir], list[Path]] = field(default=lambda cfg, run: [])
    enabled: Callable[[DictConfig], bool] = field(default=lambda cfg: True)
    backbone: bool = True
    cached: bool = False


def trains_own_agent(cfg: DictConfig) -> bool:
    """Whether the run trains BabyAI-EB's neural agent first: a ``pretrain:`` block, and ``backbone.model`` null
    or ``<output_dir>/agent`` (where the ``agent`` stage saves it); ``backbone.model=DIR`` runs an agent trained
    before instead."""
    return "pretrain" in cfg and cfg.backbone.model in (None, str(RunDir(cfg.output_dir).agent))


def resolve_own_agent(cfg: DictConfig) -> DictConfig:
    """``cfg`` with an own-agent run's null ``backbone.model`` set to ``<output_dir>/agent``, the directory the
    ``agent`` stage trains into, so every later stage loads it like any checkpoint, and ``backbone.model:
    shipped`` set to the shipped agent's directory (``memctrl.agent.shipped``). ``train`` and ``evaluate`` call it
    first; it changes nothing in any other config."""
    if trains_own_agent(cfg) and cfg.backbone.model is None:
        cfg.backbone.model = str(RunDir(cfg.output_dir).agent)
    elif cfg.backbone.get("model") == "shipped":
        from memctrl.agent.shipped import shipped_agent

        cfg.backbone.model = str(shipped_agent())
    return cfg


def backbone_inputs(cfg: DictConfig, run: RunDir) -> dict[str, Path]:
    """The local checkpoint the backbone loads, as an input of every stage that plays or embeds with it: its
    content is recorded, so an agent re-shipped in place or another checkpoint at the same path reruns those
    stages instead of reusing what the old one made. A hub id names no local directory; its revision is the
    hub's."""
    model = local_model_dir(cfg.backbone)
    return {"backbone": model} if model else {}


def offline_heads(cfg: DictConfig) -> list[str]:
    """The heads the offline stage trains: one per label rule in ``expert.labels``."""
    return [name for name in trained_by("offline") if METHODS[name].labels in cfg.expert.labels]


def expert_files(cfg: DictConfig, run: RunDir) -> list[Path]:
    # not expert/cache: an API expert's cached answers cost money and stay valid
    return [run.expert_chunks, run.expert / "buffer", run.expert / "texts.jsonl", run.expert / "stats.json"]

def head_files(cfg: DictConfig, run: RunDir, stage: str) -> list[Path]:
    heads = stage_heads(cfg, stage)
    return [*(run.checkpoint(name) for name in heads), *(run.head(name) for name in heads)]

def online_keys(cfg: DictConfig) -> tuple[str, ...]:
    if cfg.online.algorithm == "counterfactual":  # the counterfactual episodes and fits, for every round
        return (*_COUNTERFACTUAL_KEYS, "online.algorithm", "online.init")
    return _ONLINE_KEYS

def online_inputs(cfg: DictConfig, run: RunDir) -> dict[str, Path]:
    if cfg.online.algorithm == "counterfactual":  # round 0: the counterfactual stage's
        return {**backbone_inputs(cfg, run), run.relative(run.counterfactual_round(0)): run.counterfactual_round(0)}
    if cfg.online.init != "scratch":
        return {**backbone_inputs(cfg, run), run.relative(run.head(cfg.online.init)): run.head(cfg.online.init)}
    return backbone_inputs(cfg, run)

def online_files(cfg: DictConfig, run: RunDir) -> list[Path]:
    # counterfactual policy iteration's rounds after the first
    return [*head_files(cfg, run, "online"), run.policy_iteration]


# ---------------------------------------------------------------------------------------------------- table
STAGES: dict[str, Stage] = {}


def register(stage: Stage, *, before: str | None = None) -> Stage:
    """Add ``stage`` to :data:`STAGES` (at the end, or right before the stage ``before``)."""
    if stage.name in STAGES or stage.name == "all":
        raise ValueError(f"a stage named {stage.name!r} exists already; valid new names: any but {list(STAGES)}")
    items = list(STAGES.items())
    at = len(items) if before is None else [name for name, _ in items].index(before)
    items.insert(at, (stage.name, stage))
    STAGES.clear()
    STAGES.update(items)
    return stage


def unregister(name: str) -> None:
    STAGES.pop(name)


register(Stage(
    "agent", pipeline.run_agent, keys=lambda cfg: ("seed", "pretrain"), files=lambda cfg, run: [run.agent, run.pretrain],
    enabled=trains_own_agent, backbone=False,
))  # fmt: skip
register(Stage(
    "expert", pipeline.run_expert,
    keys=lambda cfg: ("seed", "subsets", "backbone", "env", "-env.num_envs", "expert", "memory.horizon",
                      "checkpoint.expert_chunk"),
    inputs=backbone_inputs, files=expert_files,
))  # fmt: skip
register(Stage(
    "offline", lambda cfg, backbone, run, logger: pipeline.run_offline(cfg, backbone, run, logger, offline_heads(cfg)),
    keys=lambda cfg: ("seed", "offline", "expert.labels"),
    heads=offline_heads, inputs=lambda cfg, run: {"expert/buffer": run.expert / "buffer"},
    files=lambda cfg, run: head_files(cfg, run, "offline"),
))  # fmt: skip
register(Stage(
    # round 0 only: the random gate's episodes and the head fitted on them
    "counterfactual", pipeline.run_counterfactual,
    keys=lambda cfg: (*_COUNTERFACTUAL_KEYS, "-counterfactual.rounds", "-counterfactual.round_eval_episodes"),
    heads=lambda cfg: trained_by("counterfactual"), inputs=backbone_inputs,
    files=lambda cfg, run: [*head_files(cfg, run, "counterfactual"), run.counterfactual_round(0)],
    enabled=lambda cfg: cfg.counterfactual.episodes_per_subset > 0,
))  # fmt: skip
register(Stage(
    "online", pipeline.run_online, keys=online_keys,
    heads=lambda cfg: [n for n in trained_by("online") if METHODS[n].algorithm == cfg.online.algorithm],
    inputs=online_inputs, files=online_files,
))  # fmt: skip
register(Stage(
    # each method's result is cached under its own key (memctrl.evaluation.cache_key)
    "eval", pipeline.run_eval, keys=lambda cfg: (),
    files=lambda cfg, run: [run / "eval", run.results, run / "results.md", run / "sweep.png"], cached=True,
))  # fmt: skip


def pipeline_stages(cfg: DictConfig) -> tuple[str, ...]:
    """The names of this run's stages, in order (those whose ``enabled`` holds)."""
    return tuple(name for name, stage in STAGES.items() if stage.enabled(cfg))


def stage_heads(cfg: DictConfig, stage: str) -> list[str]:
    """The heads ``stage`` trains under ``cfg`` (none for a stage this config does not run)."""
    entry = STAGES[stage]
    return entry.heads(cfg) if entry.enabled(cfg) else []


def stage_config(cfg: DictConfig, stage: str) -> dict[str, Any]:
    """The resolved values of the keys ``stage`` depends on, flat (``"online.lr": 1e-4``)."""
    return config_values(cfg, STAGES[stage].keys(cfg))


def discard(cfg: DictConfig, run: RunDir, stage: str) -> None:
    """Delete what ``stage`` writes, so that it runs afresh."""
    for target in STAGES[stage].files(cfg, run):
        shutil.rmtree(target) if target.is_dir() else target.unlink(missing_ok=True)
