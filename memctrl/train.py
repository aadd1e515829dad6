"""MemCtrl training: expert collection → offline BCE μ → online REINFORCE μ → evaluation of every gate.

What it does (the paper's method, end to end):

1. ``expert``: the expert (BabyAI-EB's privileged oracle on the CPU; GPT-4o or a local MLLM in the paper's
   setting) plays train-split episodes of every subset; the *student* backbone embeds what it saw; each step is
   labelled (paper rule: valid action or successful episode) into a memmap replay buffer.
2. ``offline``: μ_offline is trained with ``MemoryBCELoss`` (Adam, lr 1e-3) on class-balanced samples.
3. ``online``: μ_RL is trained with ``MemoryReinforceLoss`` on complete episodes collected by torchrl's
   ``Collector`` from ``MemoryControlEnv``, reward R = r + 1[a valid].
4. ``eval``: none, complete, simple, both heads, random at each head's keep rate, and novelty, on the eval split
   of every subset; ``results.json`` and ``results.md`` (laid out like the paper's Table 1, plus each head's
   paired difference from none, complete, novelty and random on the same episodes).

How it departs from the paper: the CPU default runs BabyAI-EB (an EmbodiedBench-style benchmark over BabyAI
worlds) and a planner stand-in instead of EB-ALFRED/EB-Habitat and a 7B MLLM; one action of each plan runs per
agent step, so the gate sees every observation; a second offline head on hindsight labels is our addition.

Run:
    python -m memctrl.train                                   # the CPU default (about 2 minutes on 2 cores)
    python -m memctrl.train --config-name toy                 # everything in seconds
    python -m memctrl.train backbone.kind=hf backbone.model=Qwen/Qwen2.5-VL-7B-Instruct \
        backbone.dtype=bfloat16 backbone.device=cuda env.render=true      # a real MLLM on a GPU
"""

from __future__ import annotations

import json
import logging
import shutil
import time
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
from memctrl.backbones import make_backbone
from memctrl.checkpoint import RunState, atomic_write_text, load_checkpoint, save_checkpoint
from memctrl.envs.factory import make_embodied_env
from memctrl.envs.memory_env import MemoryControlEnv
from memctrl.evaluate import evaluate_gate
from memctrl.factories import log_metrics, make_expert, make_logger, make_method_gate, validate_config
from memctrl.heads import MemoryHead, make_memory_actor
from memctrl.metrics import paired_comparisons, summarize
from memctrl.parallel import run_jobs
from memctrl.report import write_results

log = logging.getLogger(__name__)

STAGE_ORDER = ("expert", "offline", "online", "eval")
# What restart_stage=<stage> discards, relative to the output directory.
STAGE_FILES = {
    # Not expert/cache: an API expert's cached responses cost money and stay valid for a rerun.
    "expert": ["expert/chunks", "expert/buffer", "expert/texts.jsonl", "expert/stats.json"],
    "offline": ["checkpoints/offline_paper.pt", "checkpoints/offline_hindsight.pt", "heads/offline",
                "heads/offline_hindsight"],
    "online": ["checkpoints/online.pt", "heads/rl"],
    "eval": ["eval", "results.json", "results.md", "sweep.png"],
}  # fmt: skip


def train(cfg: DictConfig) -> dict[str, Any]:
    """Run the stages named by ``cfg.stage``, resuming whatever ``cfg.output_dir`` already holds.

    A finished stage is not redone; an unfinished one continues from its last checkpoint. Returns the results
    (empty unless ``eval`` ran).
    """
    validate_config(cfg)
    output_dir = Path(cfg.output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(output_dir / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
    state = RunState(output_dir)
    if cfg.restart_stage:
        for relative in STAGE_FILES[cfg.restart_stage]:
            target = output_dir / relative
            shutil.rmtree(target) if target.is_dir() else target.unlink(missing_ok=True)
        state.forget(cfg.restart_stage)
    torch.manual_seed(cfg.seed)
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    backbone = make_backbone(cfg.backbone)
    logger = make_logger(cfg, output_dir)
    stages = STAGE_ORDER if cfg.stage == "all" else (cfg.stage,)
    results: dict[str, Any] = {}
    for stage in stages:
        if state.is_done(stage) and stage != "eval":
            continue
        state.start(stage)
        start = time.perf_counter()
        if stage == "expert":
            run_expert(cfg, backbone, output_dir, logger)
        elif stage == "offline":
            run_offline(cfg, backbone, output_dir, logger)
        elif stage == "online":
            run_online(cfg, backbone, output_dir, logger)
        else:
            results = evaluate_methods(cfg, backbone=backbone, logger=logger)
        state.mark_done(stage)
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
                          label_key=f"label_{cfg.expert.labels}", seed=cfg.seed)  # fmt: skip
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
        rule: float(buffer.storage[: len(buffer)][f"label_{rule}"].mean()) for rule in ("paper", "hindsight")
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
    env = make_embodied_env(cfg.env, eval_set=subset, split="train")
    data, rows, stats = collect_expert_episodes(
        env, make_expert(cfg, Path(cfg.output_dir), seed=seed), backbone, num_episodes=count, seed=seed,
        episode_offset=i * cfg.expert.episodes_per_subset + first, subset_id=i, horizon=cfg.memory.horizon,
        progress=cfg.progress,
    )  # fmt: skip
    save_checkpoint(path, {"data": data.to_dict(), "rows": rows, "stats": stats, "subset": subset})


def run_offline(cfg: DictConfig, backbone: Any, output_dir: Path, logger: Any) -> dict[str, MemoryHead]:
    """Train μ_offline with BCE on the expert buffer (and μ_hindsight on the other label rule)."""
    rules = [cfg.expert.labels]
    if cfg.offline.compare_labels:
        rules.append("hindsight" if cfg.expert.labels == "paper" else "paper")
    heads = {}
    for rule in rules:
        name = _offline_name(cfg, rule)
        buffer = ExpertBuffer.load(output_dir / "expert", batch_size=cfg.offline.batch_size,
                                   label_key=f"label_{rule}", seed=cfg.seed, in_memory=True)  # fmt: skip
        buffer.balance()
        head = MemoryHead(backbone.embedding_dim, hidden_dim=cfg.offline.hidden_dim)
        loss_module = MemoryBCELoss(make_memory_actor(head))
        optimizer = torch.optim.Adam(loss_module.parameters(), lr=cfg.offline.lr)
        checkpoint = output_dir / "checkpoints" / f"offline_{rule}.pt"
        first = _resume(checkpoint, "offline", head, optimizer, buffer.generator)
        for step in tqdm(range(first, cfg.offline.steps), desc=f"offline/{rule}", disable=not cfg.progress):
            out = loss_module(buffer.sample())
            _check_finite(out["loss_bce"], f"offline/{rule}", step, checkpoint)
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
    if cfg.online.init != "scratch":  # "offline" is head_offline; "paper" / "hindsight" the head of that rule
        rule = cfg.expert.labels if cfg.online.init == "offline" else cfg.online.init
        head = MemoryHead.from_pretrained(output_dir / "heads" / _offline_name(cfg, rule))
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
    checkpoint = output_dir / "checkpoints" / "online.pt"
    first = _resume(checkpoint, "online", head, optimizer, critic=critic)
    # A resumed run draws fresh episodes: the env's episode order is seeded by the iteration it starts at.
    seed = cfg.seed + first
    if cfg.collector.num_workers > 1 or cfg.collector.backend == "ray":
        env = MemoryEnvFactory(OmegaConf.to_container(cfg, resolve=True), list(cfg.subsets), "train",
                               text_observation=cfg.collector.text_observation,
                               group_size=cfg.online.group_size)  # fmt: skip
    else:
        env = MemoryControlEnv.from_config(cfg, backbone=backbone, eval_set=list(cfg.subsets), split="train",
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
    head.save_pretrained(output_dir / "heads" / "rl")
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


def _offline_name(cfg: DictConfig, rule: str) -> str:
    """The heads/ directory of the offline head trained on ``rule``'s labels."""
    return "offline" if rule == cfg.expert.labels else f"offline_{rule}"


def _check_finite(loss: torch.Tensor, stage: str, step: int, checkpoint: Path) -> None:
    if not torch.isfinite(loss):
        kept = (
            f"the last good checkpoint is {checkpoint}"
            if checkpoint.is_file()
            else "no checkpoint was written yet"
        )
        raise FloatingPointError(f"non-finite loss ({loss.item()}) in stage {stage} at step {step}; {kept}")


def evaluate_methods(
    cfg: DictConfig, *, backbone: Any = None, logger: Any = None, report_dir: Path | None = None
) -> dict[str, Any]:
    """Evaluate ``cfg.eval.methods`` (and the horizon sweep) and write ``results.json`` / ``results.md`` under
    ``report_dir`` (default: the output directory). Methods already evaluated there are read back, not rerun."""
    output_dir = Path(cfg.output_dir)
    backbone = backbone if backbone is not None else make_backbone(cfg.backbone)
    methods = list(cfg.eval.methods)
    if cfg.offline.compare_labels and "head_offline" in methods:
        methods += [m for m in ("head_hindsight", "random_hindsight") if m not in methods]
    results = {"methods": _evaluate(cfg, backbone, methods, output_dir)}
    paired = paired_comparisons(results["methods"])  # each head against each baseline, episode by episode
    if paired:
        results["paired"] = paired
    sweep = {}
    # The sweep's columns: the training horizon (already evaluated above) among the swept ones, in order.
    horizons = list(cfg.eval.horizons)
    if horizons and cfg.memory.horizon not in horizons:
        horizons = sorted(horizons + [cfg.memory.horizon], key=lambda h: float("inf") if h is None else h)
    for horizon in horizons:
        swept = OmegaConf.merge(cfg, {"memory": {"horizon": horizon}})
        sweep["unlimited" if horizon is None else str(horizon)] = _evaluate(
            swept, backbone, methods, output_dir
        )
    if sweep:
        results["sweep"] = sweep
    results["config"] = OmegaConf.to_container(cfg, resolve=True)
    write_results(results, report_dir or output_dir, cfg.subsets)
    for name, metrics in results["methods"].items():
        log_metrics(logger, {f"eval/{name}_success": metrics["success"]["avg"],
                             f"eval/{name}_kept_fraction": metrics["kept_fraction"]}, 0)  # fmt: skip
    return results


def _evaluate(cfg: DictConfig, backbone: Any, methods: list[str], output_dir: Path) -> dict[str, dict]:
    """Every method at ``cfg.memory.horizon``; each method's summary is saved as it finishes (resumable)."""
    tag = "unlimited" if cfg.memory.horizon is None else f"h{cfg.memory.horizon}"
    tag = tag if cfg.eval.split == "eval" else f"{cfg.eval.split}_{tag}"
    out: dict[str, dict] = {}
    # random_* copies a head's keep rate, so the heads go first.
    for method in sorted(methods, key=lambda m: m.startswith("random_")):
        path = output_dir / "eval" / tag / f"{method}.json"
        if path.is_file():
            out[method] = json.loads(path.read_text())
            if "outcomes" not in out[method]:
                log.warning(
                    "%s was evaluated before per-episode outcomes were recorded, so the paired table leaves out "
                    "every comparison with %s; delete the file to re-evaluate it", path, method
                )  # fmt: skip
            continue
        keep_rate = None
        if method.startswith("random_"):
            source = "head_" + method.removeprefix("random_")
            if source not in out:
                raise ValueError(f"eval.methods has {method!r} but not {source!r}, whose keep rate it copies")
            keep_rate = out[source]["kept_fraction"]
        if cfg.collector.num_workers > 1:
            jobs = [(method, keep_rate, [subset], path.parent / method) for subset in cfg.subsets]
        else:
            jobs = [(method, keep_rate, list(cfg.subsets), path.parent / method)]
        records = [r for part in run_jobs(cfg, evaluate_method, jobs, backbone) for r in part]
        out[method] = summarize(records, cfg.subsets)
        atomic_write_text(path, json.dumps(out[method]))
    return {m: out[m] for m in methods}


def evaluate_method(
    cfg: DictConfig,
    backbone: Any,
    method: str,
    keep_rate: float | None,
    subsets: list[str],
    results_dir: Path,
) -> list:
    """One evaluation method on ``subsets`` (a job for ``run_jobs``)."""
    gate = make_method_gate(cfg, method, embedding_dim=backbone.embedding_dim, keep_rate=keep_rate)
    return evaluate_gate(cfg, gate, backbone, subsets=subsets, num_episodes=cfg.eval.episodes,
                         ask_agent_keep=method == "simple", desc=method, results_dir=results_dir)  # fmt: skip


@hydra.main(config_path="../configs", config_name="default", version_base="1.3")
def main(cfg: DictConfig) -> None:
    train(cfg)


if __name__ == "__main__":
    main()
