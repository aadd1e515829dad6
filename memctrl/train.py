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
    python -m memctrl.train                                   # the CPU default (about 2 minutes on 2 cores)
    python -m memctrl.train --config-name toy                 # everything in seconds
    python -m memctrl.train --config-name counterfactual      # + head_counterfactual (about 25 min on 2 busy cores)
    python -m memctrl.train backbone=qwen2_5_vl_7b                         # a real MLLM on a GPU
    python -m memctrl.train backbone=hf backbone.model=DIR                 # any local image-text-to-text model
"""

from __future__ import annotations

import json
import logging
import shutil
import time
import zlib
from pathlib import Path
from typing import Any

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict
from torchrl.modules import MLP, ValueOperator
from tqdm import tqdm

from collectors.expert import ExpertBuffer, collect_expert_episodes
from collectors.online import MemoryEnvFactory, make_online_collector, shutdown_collector
from losses import MemoryBCELoss, MemoryReinforceLoss
from memctrl.agent.pretrain import AGENT_DIR, is_finished, pretrain
from memctrl.checkpoint import atomic_write_text, load_checkpoint, save_checkpoint
from memctrl.config import (
    offline_heads,
    pipeline_stages,
    resolve_own_agent,
    trains_own_agent,
    validate_config,
)
from memctrl.errors import ConfigError, run_cli
from memctrl.evaluate import evaluate_methods
from memctrl.factories import (
    log_metrics,
    make_backbone,
    make_embodied_env,
    make_expert,
    make_logger,
    make_memory_env,
    needs_images,
)
from memctrl.heads import MemoryHead, make_memory_actor
from memctrl.methods import METHODS, trained_by
from memctrl.parallel import run_jobs
from memctrl.policy_iteration import DIRECTORY, POLICY_ITERATION, round_dir, run_policy_iteration, save_head
from memctrl.rundir import RunLock, RunState

log = logging.getLogger(__name__)


def stage_files(stage: str) -> list[str]:
    """What ``restart_stage=<stage>`` discards, relative to the output directory."""
    if stage == "agent":
        return ["agent", "pretrain"]
    if stage == "expert":  # not expert/cache: an API expert's cached answers cost money and stay valid
        return ["expert/chunks", "expert/buffer", "expert/texts.jsonl", "expert/stats.json"]
    if stage == "eval":
        return ["eval", "results.json", "results.md", "sweep.png"]
    heads = trained_by(stage)
    files = [f"checkpoints/{name}.pt" for name in heads] + [f"heads/{name}" for name in heads]
    if stage == "counterfactual":  # round 0; the online stage's policy iteration owns the later rounds
        return [*files, f"{DIRECTORY}/round_0"]
    if stage == "online":  # counterfactual policy iteration's rounds after the first
        return [*files, f"{DIRECTORY}/{POLICY_ITERATION}"]
    return files


def discard(output_dir: Path, stage: str) -> None:
    """Delete what ``stage`` wrote (``stage_files``), so that it runs afresh."""
    for relative in stage_files(stage):
        target = output_dir / relative
        shutil.rmtree(target) if target.is_dir() else target.unlink(missing_ok=True)


def stage_seed(seed: int, stage: str) -> int:
    """The torch seed ``stage`` starts from: a fixed function of the run's seed and the stage's name."""
    return zlib.crc32(f"{seed}/{stage}".encode())


def run_stages(cfg: DictConfig) -> tuple[str, ...]:
    """The stages of this run (``memctrl.config.pipeline_stages``)."""
    return pipeline_stages(cfg)


def stage_inputs(cfg: DictConfig, stage: str) -> dict[str, Path]:
    """The artifacts a stage reads, by name: their hashes are recorded when it finishes."""
    output_dir = Path(cfg.output_dir)
    if stage == "offline":
        return {"expert/buffer": output_dir / "expert" / "buffer"}
    if stage == "expert" and trains_own_agent(cfg):
        return {"agent": output_dir / AGENT_DIR / "model.safetensors"}
    if stage == "online" and cfg.online.algorithm == "counterfactual":  # round 0: the counterfactual stage's
        return {f"{DIRECTORY}/round_0": round_dir(output_dir, 0)}
    if stage == "online" and cfg.online.init != "scratch":
        return {f"heads/{cfg.online.init}": output_dir / "heads" / cfg.online.init}
    return {}


def train(cfg: DictConfig, *, backbone: Any = None) -> dict[str, Any]:
    """Run the stages named by ``cfg.stage``, resuming whatever ``cfg.output_dir`` already holds.

    A finished stage is reused when the settings it depends on and the artifacts it read are unchanged; an
    unfinished one continues from its last checkpoint. Returns the results (empty unless ``eval`` ran).

    Keyword Args:
        backbone: a frozen agent to use instead of building ``cfg.backbone`` (any ``Backbone``, e.g. your own;
            one process only: worker processes build theirs from the config).
    """
    validate_config(resolve_own_agent(cfg))
    if backbone is not None and cfg.collector.num_workers > 1:
        raise ConfigError(
            "train(cfg, backbone=...) runs the given agent in this process only, and collector.num_workers > 1 "
            "would build the configured one in every worker: set collector.num_workers=1"
        )
    output_dir = Path(cfg.output_dir)
    all_stages = list(run_stages(cfg))
    with RunLock(output_dir):
        state = RunState(output_dir)
        stages = all_stages if cfg.stage == "all" else [cfg.stage]
        if cfg.restart_stage:
            discard(output_dir, cfg.restart_stage)
            state.forget(cfg.restart_stage)
        state.check_config(cfg, all_stages)  # before any work: a stale finished stage stops the run here
        atomic_write_text(output_dir / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
        logger = make_logger(cfg, output_dir)
        if "agent" in stages and not (state.is_done("agent") and is_finished(output_dir / AGENT_DIR)):
            state.start("agent")  # the agent MemCtrl trains itself, before anything that runs it
            start = time.perf_counter()
            pretrain(cfg.pretrain, output_dir, seed=cfg.seed, progress=cfg.progress)
            state.mark_done("agent", cfg, {})
            log_metrics(logger, {"time/agent_s": time.perf_counter() - start}, 0)
        torch.manual_seed(cfg.seed)
        if cfg.torch_threads:
            torch.set_num_threads(cfg.torch_threads)
        stages = [stage for stage in stages if stage != "agent"]
        if backbone is None and stages:
            backbone = make_backbone(cfg.backbone)
        results: dict[str, Any] = {}
        for stage in stages:
            inputs = stage_inputs(cfg, stage)
            if state.is_done(stage) and stage != "eval":
                changed = state.inputs_changed(stage, inputs)
                if not changed:
                    continue
                log.warning("rerunning the %s stage: its inputs %s changed since it ran", stage, changed)
                discard(output_dir, stage)
                state.forget(stage)
            state.start(stage)
            # Each stage draws from its own seed, so a stage run alone (stage=online, a resumed run) makes what
            # the same stage makes in an all-stages run, whatever ran before it in this process.
            torch.manual_seed(stage_seed(cfg.seed, stage))
            start = time.perf_counter()
            if stage == "expert":
                run_expert(cfg, backbone, output_dir, logger)
            elif stage == "offline":
                run_offline(cfg, backbone, output_dir, logger)
            elif stage == "counterfactual":
                run_policy_iteration(cfg, backbone, output_dir, logger, rounds=1)
                save_head(round_dir(output_dir, 0), output_dir / "heads" / "head_counterfactual")
            elif stage == "online" and cfg.online.algorithm == "counterfactual":
                run_policy_iteration(cfg, backbone, output_dir, logger, rounds=cfg.counterfactual.rounds)
                last = round_dir(output_dir, cfg.counterfactual.rounds - 1)
                save_head(last, output_dir / "heads" / "head_cpi")
            elif stage == "online":
                run_online(cfg, backbone, output_dir, logger)
            else:
                results = evaluate_methods(cfg, backbone=backbone, logger=logger)
            state.mark_done(stage, cfg, inputs)
            log_metrics(logger, {f"time/{stage}_s": time.perf_counter() - start}, 0)
    return results


def run_expert(cfg: DictConfig, backbone: Any, output_dir: Path, logger: Any) -> ExpertBuffer:
    """Roll out the expert on every subset's train split into ``<output_dir>/expert``.

    Episodes are collected in chunks of ``checkpoint.expert_chunk``, each written atomically and seeded by its
    position, so a killed run resumes at the first missing chunk and every episode lands exactly once.
    """
    directory = output_dir / "expert"
    n, size = cfg.expert.episodes_per_subset, cfg.checkpoint.expert_chunk
    chunks = [(i, subset, c, first, min(size, n - first), directory / "chunks" / f"{i:02d}_{c:04d}.pt")
              for i, subset in enumerate(cfg.subsets) for c, first in enumerate(range(0, n, size))]  # fmt: skip
    missing = [job for job in chunks if not job[-1].is_file()]
    run_jobs(cfg, collect_expert_chunk, missing, backbone)
    loaded = [load_checkpoint(path, "expert") for *_, path in chunks]
    # Sized to the samples collected: memmap storage writes its whole capacity to disk.
    buffer = ExpertBuffer(directory, capacity=max(1, sum(len(c["rows"]) for c in loaded)),
                          label_key=f"label_{cfg.expert.labels[0]}", seed=cfg.seed)  # fmt: skip
    (directory / "texts.jsonl").unlink(missing_ok=True)
    per_subset: dict[str, list[dict]] = {}
    for chunk in loaded:
        data = TensorDict(chunk["data"], batch_size=[len(chunk["rows"])])
        buffer.extend(data, chunk["rows"])
        per_subset.setdefault(chunk["subset"], []).append(chunk["stats"])
    buffer.save()
    stats = {s: {"episodes": sum(c["episodes"] for c in cs),
                 "success": sum(c["success"] * c["episodes"] for c in cs) / sum(c["episodes"] for c in cs)}
             for s, cs in per_subset.items()}  # fmt: skip
    labels = {
        rule: float(buffer.storage[: len(buffer)][f"label_{rule}"].mean()) for rule in cfg.expert.labels
    }
    summary = {"subsets": stats, "samples": len(buffer), "positive_fraction": labels}
    atomic_write_text(directory / "stats.json", json.dumps(summary, indent=2))
    log_metrics(logger, {"rollout/expert_success": sum(s["success"] for s in stats.values()) / len(stats),
                         "rollout/expert_samples": len(buffer)}, 0)  # fmt: skip
    return buffer


def collect_expert_chunk(
    cfg: DictConfig, backbone: Any, i: int, subset: str, c: int, first: int, count: int, path: Path
) -> None:
    """Expert chunk ``c`` of subset ``i``: ``count`` episodes seeded by the chunk's position, saved atomically."""
    seed = cfg.seed * 1_000_003 + i * 10_007 + c
    env = make_embodied_env(cfg.env, eval_set=subset, split="train", render=needs_images(cfg))
    data, rows, stats = collect_expert_episodes(
        env, make_expert(cfg, Path(cfg.output_dir), seed=seed), backbone, num_episodes=count, seed=seed,
        episode_offset=i * cfg.expert.episodes_per_subset + first, subset_id=i, horizon=cfg.memory.horizon,
        label_rules=list(cfg.expert.labels), progress=cfg.progress,
    )  # fmt: skip
    save_checkpoint(path, {"data": data.to_dict(), "rows": rows, "stats": stats, "subset": subset})


def run_offline(cfg: DictConfig, backbone: Any, output_dir: Path, logger: Any) -> dict[str, MemoryHead]:
    """Train one head with BCE on the expert buffer per label rule in ``expert.labels`` (``head_<rule>``)."""
    heads = {}
    for name in offline_heads(cfg):
        rule = METHODS[name].labels
        buffer = ExpertBuffer.load(output_dir / "expert", batch_size=cfg.offline.batch_size,
                                   label_key=f"label_{rule}", seed=cfg.seed, in_memory=True)  # fmt: skip
        buffer.balance()
        head = MemoryHead(backbone.embedding_dim, hidden_dim=cfg.offline.hidden_dim)
        loss_module = MemoryBCELoss(make_memory_actor(head), class_weight="none")  # the sampler balances
        optimizer = torch.optim.Adam(loss_module.parameters(), lr=cfg.offline.lr)
        checkpoint = output_dir / "checkpoints" / f"{name}.pt"
        first = _resume(checkpoint, "offline", head, optimizer, buffer.generator)
        for step in tqdm(range(first, cfg.offline.steps), desc=f"offline/{name}", disable=not cfg.progress):
            out = loss_module(buffer.sample())
            _check_finite(out["loss_bce"], f"offline/{name}", step, checkpoint)
            optimizer.zero_grad()
            out["loss_bce"].backward()
            optimizer.step()
            if step % 50 == 0 or step == cfg.offline.steps - 1:
                log_metrics(logger, {f"train/{name}_loss": out["loss_bce"].item(),
                                     f"train/{name}_accuracy": out["accuracy"].item()}, step)  # fmt: skip
            if (step + 1) % cfg.checkpoint.offline_every == 0:
                _save(checkpoint, head, optimizer, step + 1, buffer.generator)
        head.save_pretrained(output_dir / "heads" / name)
        heads[name] = head
    return heads


def run_online(cfg: DictConfig, backbone: Any, output_dir: Path, logger: Any) -> MemoryHead:
    """Train μ_RL with REINFORCE on complete episodes from torchrl's ``Collector``."""
    if cfg.online.init != "scratch":  # fine-tune that offline head
        head = MemoryHead.from_pretrained(output_dir / "heads" / cfg.online.init)
        head.check_backbone(backbone.embedding_dim)
    else:
        head = MemoryHead(backbone.embedding_dim, hidden_dim=cfg.offline.hidden_dim)
    actor = make_memory_actor(head)
    critic = None
    if cfg.online.baseline == "value":  # V(e_t), the same shape as μ: a 3-layer MLP on the embedding
        hidden = cfg.offline.hidden_dim
        critic = ValueOperator(MLP(in_features=backbone.embedding_dim, out_features=1, num_cells=[hidden, hidden]),
                               in_keys=["embedding"])  # fmt: skip
    loss_module = MemoryReinforceLoss(
        actor,
        gamma=cfg.online.gamma,
        baseline=cfg.online.baseline,
        critic_network=critic,
        normalize_advantage=cfg.online.normalize_advantage,
        entropy_coeff=cfg.online.entropy_coeff,
    )
    optimizer = torch.optim.Adam(loss_module.parameters(), lr=cfg.online.lr)
    checkpoint = output_dir / "checkpoints" / "head_rl.pt"
    first = _resume(checkpoint, "online", head, optimizer, critic=critic)
    # A resumed run draws fresh episodes: the env's episode order is seeded by the iteration it starts at.
    seed = cfg.seed + first
    if cfg.collector.num_workers > 1 or cfg.collector.backend == "ray":
        env = MemoryEnvFactory(OmegaConf.to_container(cfg, resolve=True), list(cfg.subsets), "train",
                               text_observation=cfg.collector.text_observation,
                               group_size=cfg.online.group_size)  # fmt: skip
    else:
        env = make_memory_env(cfg, backbone=backbone, eval_set=list(cfg.subsets), split="train",
                              text_observation=cfg.collector.text_observation, seed=seed,
                              group_size=cfg.online.group_size)  # fmt: skip
    collector = make_online_collector(
        env, actor, episodes_per_batch=cfg.online.episodes_per_batch, num_workers=cfg.collector.num_workers,
        sync=cfg.collector.sync, backend=cfg.collector.backend, seed=seed,
    )  # fmt: skip
    try:
        bar = tqdm(initial=first, total=cfg.online.iterations, desc="online", disable=not cfg.progress)
        for iteration, batch in enumerate(collector, start=first):
            if iteration >= cfg.online.iterations:
                break
            out = loss_module(batch)
            loss = out["loss_actor"] + out["loss_entropy"] + out.get("loss_value", 0.0)
            _check_finite(loss, "online", iteration, checkpoint)
            optimizer.zero_grad()
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(loss_module.parameters(), cfg.online.grad_clip)
            optimizer.step()
            collector.update_policy_weights_()
            done = batch["next", "done"].reshape(-1)
            log_metrics(
                logger,
                {
                    "train/rl_loss_actor": out["loss_actor"].item(),
                    "train/rl_entropy": out["entropy"].item(),
                    "train/rl_grad_norm": float(grad_norm),
                    "rollout/return": batch["next", "reward"].sum().item() / max(1, int(done.sum())),
                    "rollout/success": batch["next", "task_success"].reshape(-1)[done].mean().item(),
                    "rollout/keep_rate": batch["action"].mean().item(),
                },
                iteration,
            )
            bar.update(1)
            if (iteration + 1) % cfg.checkpoint.online_every == 0:
                _save(checkpoint, head, optimizer, iteration + 1, critic=critic)
        bar.close()
    finally:
        shutdown_collector(collector)
        if cfg.torch_threads:  # MultiSyncCollector.shutdown() resets torch's thread count
            torch.set_num_threads(cfg.torch_threads)
    head.save_pretrained(output_dir / "heads" / "head_rl")
    return head


def _save(path: Path, head: MemoryHead, optimizer: torch.optim.Optimizer, step: int,
          generator: torch.Generator | None = None, critic: torch.nn.Module | None = None) -> None:  # fmt: skip
    state = {"head": head.state_dict(), "optimizer": optimizer.state_dict(), "step": step,
             "torch_rng": torch.get_rng_state()}  # fmt: skip
    if generator is not None:
        state["sampler_rng"] = generator.get_state()
    if critic is not None:
        state["critic"] = critic.state_dict()
    save_checkpoint(path, state)


def _resume(path: Path, stage: str, head: MemoryHead, optimizer: torch.optim.Optimizer,
            generator: torch.Generator | None = None, critic: torch.nn.Module | None = None) -> int:  # fmt: skip
    """Restore a stage's checkpoint if there is one; returns the step to continue from."""
    if not path.is_file():
        return 0
    state = load_checkpoint(path, stage)
    head.load_state_dict(state["head"])
    if critic is not None:
        critic.load_state_dict(state["critic"])
    optimizer.load_state_dict(state["optimizer"])
    torch.set_rng_state(state["torch_rng"])
    if generator is not None:
        generator.set_state(state["sampler_rng"])
    return int(state["step"])


def _check_finite(loss: torch.Tensor, stage: str, step: int, checkpoint: Path) -> None:
    if not torch.isfinite(loss):
        kept = (
            f"the last good checkpoint is {checkpoint}"
            if checkpoint.is_file()
            else "no checkpoint was written yet"
        )
        raise FloatingPointError(f"non-finite loss ({loss.item()}) in stage {stage} at step {step}; {kept}")


@hydra.main(config_path="pkg://configs", config_name="default", version_base="1.3")
def main(cfg: DictConfig) -> None:
    run_cli(train, cfg)


if __name__ == "__main__":
    main()
