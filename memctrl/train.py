"""MemCtrl training: expert collection → offline BCE μ → online REINFORCE μ → evaluation of every gate.

What it does (the paper's method, end to end):

1. ``expert``: the expert (BabyAI-EB's privileged oracle on the CPU; GPT-4o or a local MLLM in the paper's
   setting) plays train-split episodes of every subset; the *student* backbone embeds what it saw; each step is
   labelled (paper rule: valid action or successful episode) into a memmap replay buffer.
2. ``offline``: μ_offline is trained with ``MemoryBCELoss`` (Adam, lr 1e-3) on class-balanced samples.
3. ``online``: μ_RL is trained with ``MemoryReinforceLoss`` on complete episodes collected by torchrl's
   ``Collector`` from ``MemoryControlEnv``, reward R = r + 1[a valid].
4. ``eval``: none, complete, simple, both heads, random at each head's keep rate, and novelty, on the eval split
   of every subset; ``results.json`` and ``results.md`` (laid out like the paper's Table 1).

How it departs from the paper: the CPU default runs BabyAI-EB (an EmbodiedBench-style benchmark over BabyAI
worlds) and a planner stand-in instead of EB-ALFRED/EB-Habitat and a 7B MLLM; one action of each plan runs per
agent step, so the gate sees every observation; a second offline head on hindsight labels is our addition.

Run:
    python -m memctrl.train                                   # the CPU default (about 10 minutes on 2 cores)
    python -m memctrl.train --config-name toy                 # everything in seconds
    python -m memctrl.train backbone.kind=hf backbone.model=Qwen/Qwen2.5-VL-7B-Instruct \
        backbone.dtype=bfloat16 backbone.device=cuda env.render=true      # a real MLLM on a GPU
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.collectors import Collector
from tqdm import tqdm

from collectors.expert import ExpertBuffer, collect_expert_episodes
from losses import MemoryBCELoss, MemoryReinforceLoss
from memctrl.backbones import make_backbone
from memctrl.envs.factory import make_embodied_env
from memctrl.envs.memory_env import MemoryControlEnv
from memctrl.evaluate import evaluate_gate
from memctrl.factories import log_metrics, make_expert, make_logger, validate_config
from memctrl.gates import make_gate
from memctrl.heads import MemoryHead, make_memory_actor
from memctrl.metrics import summarize
from memctrl.report import write_results

HEADS = {"head_offline": "offline", "head_rl": "rl", "head_hindsight": "offline_hindsight"}


def train(cfg: DictConfig) -> dict[str, Any]:
    """Run the stages named by ``cfg.stage`` and return the results (empty unless ``eval`` ran)."""
    validate_config(cfg)
    output_dir = Path(cfg.output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    (output_dir / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    torch.manual_seed(cfg.seed)
    backbone = make_backbone(cfg.backbone)
    logger = make_logger(cfg, output_dir)
    stages = ("expert", "offline", "online", "eval") if cfg.stage == "all" else (cfg.stage,)
    results: dict[str, Any] = {}
    for stage in stages:
        start = time.perf_counter()
        if stage == "expert":
            run_expert(cfg, backbone, output_dir, logger)
        elif stage == "offline":
            run_offline(cfg, backbone, output_dir, logger)
        elif stage == "online":
            run_online(cfg, backbone, output_dir, logger)
        else:
            results = evaluate_methods(cfg, backbone=backbone, logger=logger)
        log_metrics(logger, {f"time/{stage}_s": time.perf_counter() - start}, 0)
    return results


def run_expert(cfg: DictConfig, backbone: Any, output_dir: Path, logger: Any) -> ExpertBuffer:
    """Roll out the expert on every subset's train split into ``<output_dir>/expert``."""
    directory = output_dir / "expert"
    buffer = ExpertBuffer(directory, label_key=f"label_{cfg.expert.labels}")
    (directory / "texts.jsonl").unlink(missing_ok=True)
    expert = make_expert(cfg, output_dir)
    stats = {}
    n = cfg.expert.episodes_per_subset
    for i, subset in enumerate(tqdm(cfg.subsets, desc="expert", disable=not cfg.progress)):
        env = make_embodied_env(cfg.env, eval_set=subset, split="train")
        data, rows, stats[subset] = collect_expert_episodes(
            env, expert, backbone, num_episodes=n, seed=cfg.seed + i, episode_offset=i * n, subset_id=i
        )
        buffer.extend(data, rows)
    buffer.save()
    labels = {rule: float(buffer.storage[: len(buffer)][f"label_{rule}"].mean()) for rule in ("paper", "hindsight")}
    summary = {"subsets": stats, "samples": len(buffer), "positive_fraction": labels}
    (directory / "stats.json").write_text(json.dumps(summary, indent=2))
    log_metrics(logger, {"rollout/expert_success": sum(s["success"] for s in stats.values()) / len(stats),
                         "rollout/expert_samples": len(buffer)}, 0)  # fmt: skip
    return buffer


def run_offline(cfg: DictConfig, backbone: Any, output_dir: Path, logger: Any) -> dict[str, MemoryHead]:
    """Train μ_offline with BCE on the expert buffer (and μ_hindsight on the other label rule)."""
    rules = [cfg.expert.labels]
    if cfg.offline.compare_labels:
        rules.append("hindsight" if cfg.expert.labels == "paper" else "paper")
    heads = {}
    for rule in rules:
        name = "offline" if rule == cfg.expert.labels else f"offline_{rule}"
        buffer = ExpertBuffer.load(output_dir / "expert", batch_size=cfg.offline.batch_size, label_key=f"label_{rule}")
        buffer.balance()
        head = MemoryHead(backbone.embedding_dim, hidden_dim=cfg.offline.hidden_dim)
        loss_module = MemoryBCELoss(make_memory_actor(head))
        optimizer = torch.optim.Adam(loss_module.parameters(), lr=cfg.offline.lr)
        for step in tqdm(range(cfg.offline.steps), desc=f"offline/{rule}", disable=not cfg.progress):
            out = loss_module(buffer.sample())
            optimizer.zero_grad()
            out["loss_bce"].backward()
            optimizer.step()
            if step % 50 == 0 or step == cfg.offline.steps - 1:
                log_metrics(logger, {f"train/{name}_loss": out["loss_bce"].item(),
                                     f"train/{name}_accuracy": out["accuracy"].item()}, step)  # fmt: skip
        head.save_pretrained(output_dir / "heads" / name)
        heads[name] = head
    return heads


def run_online(cfg: DictConfig, backbone: Any, output_dir: Path, logger: Any) -> MemoryHead:
    """Train μ_RL with REINFORCE on complete episodes from torchrl's ``Collector``."""
    if cfg.online.init == "offline":
        head = MemoryHead.from_pretrained(output_dir / "heads" / "offline")
        head.check_backbone(backbone.embedding_dim)
    else:
        head = MemoryHead(backbone.embedding_dim, hidden_dim=cfg.offline.hidden_dim)
    actor = make_memory_actor(head)
    env = MemoryControlEnv.from_config(cfg, backbone=backbone, eval_set=list(cfg.subsets), split="train")
    loss_module = MemoryReinforceLoss(
        actor,
        gamma=cfg.online.gamma,
        baseline=cfg.online.baseline,
        normalize_advantage=cfg.online.normalize_advantage,
        entropy_coeff=cfg.online.entropy_coeff,
    )
    optimizer = torch.optim.Adam(loss_module.parameters(), lr=cfg.online.lr)
    collector = Collector(
        env,
        actor,
        frames_per_batch=cfg.online.episodes_per_batch * 30,
        trajs_per_batch=cfg.online.episodes_per_batch,
        traj_format="cat",
        auto_register_policy_transforms=False,
    )
    try:
        bar = tqdm(total=cfg.online.iterations, desc="online", disable=not cfg.progress)
        for iteration, batch in enumerate(collector):
            out = loss_module(batch)
            loss = out["loss_actor"] + out["loss_entropy"]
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
            if iteration + 1 >= cfg.online.iterations:
                break
        bar.close()
    finally:
        collector.shutdown()
    head.save_pretrained(output_dir / "heads" / "rl")
    return head


def evaluate_methods(cfg: DictConfig, *, backbone: Any = None, logger: Any = None) -> dict[str, Any]:
    """Evaluate ``cfg.eval.methods`` (and the horizon sweep) and write ``results.json`` / ``results.md``."""
    output_dir = Path(cfg.output_dir)
    backbone = backbone if backbone is not None else make_backbone(cfg.backbone)
    methods = list(cfg.eval.methods)
    if cfg.offline.compare_labels and "head_offline" in methods:
        methods += [m for m in ("head_hindsight", "random_hindsight") if m not in methods]
    results = {"methods": _evaluate(cfg, backbone, methods, output_dir)}
    sweep = {}
    for horizon in cfg.eval.horizons:
        swept = OmegaConf.merge(cfg, {"memory": {"horizon": horizon}})
        sweep["unlimited" if horizon is None else str(horizon)] = _evaluate(swept, backbone, methods, output_dir)
    if sweep:
        results["sweep"] = sweep
    results["config"] = OmegaConf.to_container(cfg, resolve=True)
    write_results(results, output_dir, cfg.subsets)
    for name, metrics in results["methods"].items():
        log_metrics(logger, {f"eval/{name}_success": metrics["success"]["avg"],
                             f"eval/{name}_kept_fraction": metrics["kept_fraction"]}, 0)  # fmt: skip
    return results


def _evaluate(cfg: DictConfig, backbone: Any, methods: list[str], output_dir: Path) -> dict[str, dict]:
    out: dict[str, dict] = {}
    heads = {}
    for method in methods:  # heads first: the random controls need their keep rates
        if method.startswith("head_"):
            heads[method] = MemoryHead.from_pretrained(output_dir / "heads" / HEADS[method])
            heads[method].check_backbone(backbone.embedding_dim)
    for method in sorted(methods, key=lambda m: m.startswith("random_")):
        if method.startswith("head_"):
            gate = make_gate("head", head=heads[method])
        elif method.startswith("random_"):
            source = "head_" + method.removeprefix("random_")
            if source not in out:
                raise ValueError(f"eval.methods has {method!r} but not {source!r}, whose keep rate it copies")
            gate = make_gate("random", keep_rate=out[source]["kept_fraction"], seed=cfg.seed)
        else:
            gate = make_gate(method, novelty_threshold=cfg.eval.novelty_threshold)
        records = evaluate_gate(
            cfg, gate, backbone, subsets=cfg.subsets, num_episodes=cfg.eval.episodes,
            ask_agent_keep=method == "simple", desc=method,
        )  # fmt: skip
        out[method] = summarize(records, cfg.subsets)
    return {m: out[m] for m in methods}


@hydra.main(config_path="../configs", config_name="default", version_base="1.3")
def main(cfg: DictConfig) -> None:
    train(cfg)


if __name__ == "__main__":
    main()
