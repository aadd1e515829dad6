"""MemCtrl training: expert collection → offline BCE μ → online REINFORCE μ → evaluation of every gate.

What it does (the paper's method, end to end):

1. ``expert``: the expert (BabyAI-EB's privileged oracle on the CPU; GPT-4o or a local MLLM in the paper's
   setting) plays train-split episodes of every subset; the *student* backbone embeds what it saw; each step is
   labelled (paper rule: valid action or successful episode) into a memmap replay buffer.
2. ``offline``: one head per label rule in ``expert.labels`` (``head_paper``, ``head_hindsight``) is trained with
   ``MemoryBCELoss`` (Adam, lr 1e-3) on class-balanced samples.
3. ``counterfactual`` (on when ``counterfactual.episodes_per_subset > 0``, as in ``--config-name counterfactual``):
   the student agent plays train episodes under a random gate, every keep decision is replayed flipped, and
   ``head_counterfactual`` is fitted with BCE on ``1[Δ > 0]`` weighted by ``|Δ|`` (``memctrl.policy_iteration``).
4. ``online``: μ_RL (``head_rl``) is trained with ``MemoryReinforceLoss`` on complete episodes collected by torchrl's
   ``Collector`` from ``MemoryControlEnv``, reward R = r + 1[a valid]; or, with ``online.algorithm=counterfactual``,
   ``head_cpi`` by counterfactual policy iteration (``counterfactual.rounds`` rounds of collecting under the head
   and refitting).
5. ``eval``: every method in ``eval.methods`` (``memctrl.methods``) on the eval split of every subset, through
   ``memctrl.evaluate``; ``results.json`` and ``results.md`` (laid out like the paper's Table 1, plus each head's
   paired difference from its rivals on the same episodes).

The run directory holds one writer at a time and knows what produced each stage (``memctrl.rundir``): a finished
stage is reused only when the settings it depends on are unchanged, and a rerun with other settings stops at
start-up, naming the keys.

How it departs from the paper: the CPU default runs BabyAI-EB (an EmbodiedBench-style benchmark over BabyAI
worlds) and a planner stand-in instead of EB-ALFRED/EB-Habitat and a 7B MLLM; one action of each plan runs per
agent step, so the gate sees every observation; a second offline head on hindsight labels is our addition.

Run:
    python -m memctrl.train                                   # the CPU default (about 6 minutes on 2 cores)
    python -m memctrl.train --config-name toy                 # everything in seconds
    python -m memctrl.train --config-name counterfactual      # + head_counterfactual (about 25 min on 2 busy cores)
    python -m memctrl.train backbone=qwen2_5_vl_7b                         # a real MLLM on a GPU
    python -m memctrl.train backbone=hf backbone.model=DIR                 # any local image-text-to-text model
"""

from __future__ import annotations

import logging
import time
from typing import Any

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from memctrl.checkpoint import atomic_write_text
from memctrl.config import resolve_methods, resolve_subsets, restart_stages, validate_config
from memctrl.errors import ConfigError, run_cli
from memctrl.factories import log_metrics, make_backbone, make_logger
from memctrl.pipeline import stage_seed
from memctrl.rundir import RunDir, RunLock, RunState
from memctrl.stages import STAGES, discard, pipeline_stages, resolve_own_agent, stage_config

log = logging.getLogger(__name__)


def train(cfg: DictConfig, *, backbone: Any = None) -> dict[str, Any]:
    """Run the stages named by ``cfg.stage``, resuming whatever ``cfg.output_dir`` already holds.

    A finished stage is reused when the settings it depends on and the artifacts it read are unchanged; an
    unfinished one continues from its last checkpoint if it started with the same settings. Before anything is
    deleted or run, the whole request is checked: every finished stage's files against their recorded sizes and
    hashes, every finished or started stage's settings (those ``restart_stage`` names excepted). Returns the
    results (empty unless ``eval`` ran).

    Keyword Args:
        backbone: a frozen agent to use instead of building ``cfg.backbone`` (any ``Backbone``, e.g. your own;
            one process only: worker processes build theirs from the config).
    """
    validate_config(resolve_own_agent(cfg))
    resolve_subsets(resolve_methods(cfg))
    if backbone is not None and cfg.collector.num_workers > 1:
        raise ConfigError(
            "train(cfg, backbone=...) runs the given agent in this process only, and collector.num_workers > 1 "
            "would build the configured one in every worker: set collector.num_workers=1"
        )
    run = RunDir(cfg.output_dir)
    names = list(pipeline_stages(cfg))
    restart = restart_stages(cfg)
    with RunLock(run.root):
        state = RunState(run.root)
        # The whole request is checked before anything is deleted: damaged files, then changed settings.
        for name in names:
            if name not in restart and not STAGES[name].cached:
                state.verify(name)
        state.check_config({name: stage_config(cfg, name) for name in names if name not in restart}, restart=restart)
        for name in restart:
            discard(cfg, run, name)
            state.forget(name)
        atomic_write_text(run.config, OmegaConf.to_yaml(cfg, resolve=True))
        logger = make_logger(cfg, run.logs)
        if cfg.torch_threads:
            torch.set_num_threads(cfg.torch_threads)
        results: dict[str, Any] = {}
        for name in names if cfg.stage == "all" else [cfg.stage]:
            stage = STAGES[name]
            inputs = stage.inputs(cfg, run)
            if state.is_done(name) and not stage.cached:
                changed = state.inputs_changed(name, inputs)
                if not changed:
                    continue
                log.warning("rerunning the %s stage: its inputs %s changed since it ran", name, changed)
                discard(cfg, run, name)
                state.forget(name)
            if stage.backbone and backbone is None:
                torch.manual_seed(cfg.seed)
                backbone = make_backbone(cfg.backbone)
            config = stage_config(cfg, name)
            state.start(name, config)
            # Each stage draws from its own seed, so a stage run alone (stage=online, a resumed run) makes what
            # the same stage makes in an all-stages run, whatever ran before it in this process.
            torch.manual_seed(stage_seed(cfg.seed, name))
            start = time.perf_counter()
            out = stage.run(cfg, backbone, run, logger)
            results = out if stage.cached else results
            state.mark_done(name, config, inputs, [] if stage.cached else stage.files(cfg, run))
            log_metrics(logger, {f"time/{name}_s": time.perf_counter() - start}, 0)
    return results


@hydra.main(config_path="pkg://configs", config_name="default", version_base="1.3")
def main(cfg: DictConfig) -> None:
    run_cli(train, cfg)


if __name__ == "__main__":
    main()
