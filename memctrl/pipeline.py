"""What each stage does: the work ``memctrl.stages.STAGES`` runs (``run(cfg, backbone, run_dir, logger)``).

``agent`` trains the agent MemCtrl trains itself, ``expert`` collects the expert's labelled steps, ``offline`` fits
the BCE heads, ``counterfactual`` the head of branched episodes, ``online`` μ_RL by REINFORCE (or counterfactual
policy iteration) and ``eval`` evaluates every method. Each is resumable from its own checkpoints; the bookkeeping
around them (settings, inputs, recorded files) is the stage table's.
"""

from __future__ import annotations

import json
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict
from torchrl.modules import MLP, ValueOperator

from collectors.expert import ExpertBuffer, collect_expert_episodes
from collectors.online import MemoryEnvFactory, make_online_collector, shutdown_collector
from losses import MemoryBCELoss, MemoryReinforceLoss
from memctrl.agent.pretrain import pretrain
from memctrl.checkpoint import atomic_write_text, load_checkpoint, save_checkpoint
from memctrl.evaluation import evaluate_methods
from memctrl.factories import log_metrics, make_embodied_env, make_expert, make_memory_env, needs_images
from memctrl.heads import MemoryHead, fit_bce, make_memory_actor
from memctrl.methods import METHODS
from memctrl.parallel import run_jobs
from memctrl.policy_iteration import run_policy_iteration, save_head
from memctrl.progress import StageProgress
from memctrl.rundir import RunDir


def stage_seed(seed: int, stage: str) -> int:
    """The torch seed ``stage`` starts from: a fixed function of the run's seed and the stage's name."""
    return zlib.crc32(f"{seed}/{stage}".encode())


# ---------------------------------------------------------------------------------------------------- agent
def run_agent(cfg: DictConfig, backbone: Any, run: RunDir, logger: Any) -> None:
    """Train (or resume) the agent MemCtrl trains itself into ``<output_dir>/agent``."""
    pretrain(cfg.pretrain, run.root, seed=cfg.seed, progress=cfg.progress)


# --------------------------------------------------------------------------------------------------- expert


def run_expert(cfg: DictConfig, backbone: Any, run: RunDir, logger: Any) -> ExpertBuffer:
    """Roll out the expert on every subset's train split into ``<output_dir>/expert``.

    Episodes are collected in chunks of ``checkpoint.expert_chunk``, each written atomically and seeded by its
    position, so a killed run resumes at the first missing chunk and every episode lands exactly once.
    """
    n, size = cfg.expert.episodes_per_subset, cfg.checkpoint.expert_chunk
    chunks = [(i, subset, c, first, min(size, n - first), run.expert_chunk(i, c))
              for i, subset in enumerate(cfg.subsets) for c, first in enumerate(range(0, n, size))]  # fmt: skip
    missing = [job for job in chunks if not job[-1].is_file()]
    left = sum(job[4] for job in missing)
    with StageProgress("expert", len(cfg.subsets) * n, initial=len(cfg.subsets) * n - left,
                       enabled=cfg.progress) as bar:  # fmt: skip
        run_jobs(cfg, collect_expert_chunk, missing, backbone, on_episode=bar.tick,
                 sizes=[job[4] for job in missing], on_done=bar.update)  # fmt: skip
    loaded = [load_checkpoint(path, "expert") for *_, path in chunks]
    # Sized to the samples collected: memmap storage writes its whole capacity to disk.
    buffer = ExpertBuffer(run.expert, capacity=max(1, sum(len(c["rows"]) for c in loaded)),
                          label_key=f"label_{cfg.expert.labels[0]}", seed=cfg.seed)  # fmt: skip
    (run.expert / "texts.jsonl").unlink(missing_ok=True)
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
    atomic_write_text(run.expert / "stats.json", json.dumps(summary, indent=2))
    log_metrics(logger, {"rollout/expert_success": sum(s["success"] for s in stats.values()) / len(stats),
                         "rollout/expert_samples": len(buffer)}, 0)  # fmt: skip
    return buffer


def collect_expert_chunk(
    cfg: DictConfig, backbone: Any, i: int, subset: str, c: int, first: int, count: int, path: Path,
    on_episode: Callable[[], None] | None = None,
) -> None:
    """Expert chunk ``c`` of subset ``i``: ``count`` episodes seeded by the chunk's position, saved atomically."""
    seed = cfg.seed * 1_000_003 + i * 10_007 + c
    env = make_embodied_env(cfg.env, eval_set=subset, split="train", render=needs_images(cfg))
    data, rows, stats = collect_expert_episodes(
        env, make_expert(cfg, RunDir(cfg.output_dir), seed=seed), backbone, num_episodes=count,
        seed=seed, episode_offset=i * cfg.expert.episodes_per_subset + first, subset_id=i,
        horizon=cfg.memory.horizon, label_rules=list(cfg.expert.labels), on_episode=on_episode,
    )  # fmt: skip
    save_checkpoint(path, {"data": data.to_dict(), "rows": rows, "stats": stats, "subset": subset})


# -------------------------------------------------------------------------------------------------- offline


def run_offline(cfg: DictConfig, backbone: Any, run: RunDir, logger: Any, heads: list[str]) -> dict[str, MemoryHead]:
    """Train each of ``heads`` with BCE on the expert buffer, one per label rule in ``expert.labels``."""
    with StageProgress("offline", len(heads) * cfg.offline.steps, unit="steps", enabled=cfg.progress) as bar:
        return {name: train_offline_head(cfg, backbone, run, logger, name, on_step=bar.update) for name in heads}


def train_offline_head(
    cfg: DictConfig, backbone: Any, run: RunDir, logger: Any, name: str,
    on_step: Callable[[int], None] | None = None,
) -> MemoryHead:
    """``name`` (an offline head) trained with BCE on class-balanced samples of its label rule; resumable.
    ``on_step(n)`` reports ``n`` more steps done (the ones a resumed run skips, then one per step)."""
    buffer = ExpertBuffer.load(run.expert, batch_size=cfg.offline.batch_size, label_key=f"label_{METHODS[name].labels}",
                               seed=cfg.seed, in_memory=True)  # fmt: skip
    buffer.balance()
    head = MemoryHead(backbone.embedding_dim, hidden_dim=cfg.offline.hidden_dim)
    loss_module = MemoryBCELoss(make_memory_actor(head), class_weight="none")  # the sampler balances
    optimizer = torch.optim.Adam(loss_module.parameters(), lr=cfg.offline.lr)
    checkpoint = run.checkpoint(name)
    first = _resume(checkpoint, "offline", head, optimizer, buffer.generator)
    done = on_step or (lambda n: None)
    done(first)

    def after_step(step: int, out: TensorDict) -> None:
        done(1)
        if step % 50 == 0 or step == cfg.offline.steps - 1:
            log_metrics(logger, {f"train/{name}_loss": out["loss_bce"].item(),
                                 f"train/{name}_accuracy": out["accuracy"].item()}, step)  # fmt: skip
        if (step + 1) % cfg.checkpoint.offline_every == 0:
            _save(checkpoint, head, optimizer, step + 1, buffer.generator)

    fit_bce(loss_module, optimizer, buffer.sample, steps=range(first, cfg.offline.steps), name=f"offline/{name}",
            on_step=after_step, checkpoint=checkpoint)  # fmt: skip
    head.save_pretrained(run.head(name))
    return head


# ------------------------------------------------------------------------------------------- counterfactual
def run_counterfactual(cfg: DictConfig, backbone: Any, run: RunDir, logger: Any) -> None:
    run_policy_iteration(cfg, backbone, run.root, logger, rounds=1)
    save_head(run.counterfactual_round(0), run.head("head_counterfactual"))


# --------------------------------------------------------------------------------------------------- online


def run_online(cfg: DictConfig, backbone: Any, run: RunDir, logger: Any) -> MemoryHead:
    if cfg.online.algorithm == "counterfactual":
        run_policy_iteration(cfg, backbone, run.root, logger, rounds=cfg.counterfactual.rounds, stage="online")
        save_head(run.counterfactual_round(cfg.counterfactual.rounds - 1), run.head("head_cpi"))
        return MemoryHead.from_pretrained(run.head("head_cpi"))
    return run_reinforce(cfg, backbone, run, logger)


def run_reinforce(cfg: DictConfig, backbone: Any, run: RunDir, logger: Any) -> MemoryHead:
    """Train μ_RL with REINFORCE on complete episodes from torchrl's ``Collector``."""
    if cfg.online.init != "scratch":  # fine-tune that offline head
        head = MemoryHead.from_pretrained(run.head(cfg.online.init))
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
    checkpoint = run.checkpoint("head_rl")
    first = _resume(checkpoint, "online", head, optimizer, critic=critic)
    # In one process every batch is a fixed function of (seed, iteration): the env's episode draws, the agent's
    # and the policy's random numbers are reseeded and the collector reset before it, so a resumed run collects
    # exactly what the uninterrupted one would have (the episodes in flight at a batch's end are dropped). Worker
    # processes cannot be reseeded between batches: a resumed run there draws fresh episodes from seed + first.
    exact = cfg.collector.num_workers <= 1 and cfg.collector.backend == "local"
    seed = cfg.seed + (0 if exact else first)
    if not exact:
        env = MemoryEnvFactory(make_memory_env, OmegaConf.to_container(cfg, resolve=True), list(cfg.subsets),
                               "train", text_observation=cfg.collector.text_observation,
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
        per_batch = cfg.online.episodes_per_batch
        bar = StageProgress("online", cfg.online.iterations * per_batch, initial=first * per_batch,
                            enabled=cfg.progress)  # fmt: skip
        batches = iter(collector)
        for iteration in range(first, cfg.online.iterations):
            if exact:
                batch_seed = stage_seed(cfg.seed, f"online/{iteration}")
                env.set_seed(batch_seed)
                backbone.reseed(batch_seed)
                torch.manual_seed(batch_seed)
                collector.reset()
            batch = next(batches)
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
            bar.update(per_batch)
            if (iteration + 1) % cfg.checkpoint.online_every == 0:
                _save(checkpoint, head, optimizer, iteration + 1, critic=critic)
        bar.close()
    finally:
        shutdown_collector(collector)
        if cfg.torch_threads:  # MultiSyncCollector.shutdown() resets torch's thread count
            torch.set_num_threads(cfg.torch_threads)
    head.save_pretrained(run.head("head_rl"))
    return head


# ----------------------------------------------------------------------------------------------------- eval
def run_eval(cfg: DictConfig, backbone: Any, run: RunDir, logger: Any) -> dict[str, Any]:
    return evaluate_methods(cfg, backbone=backbone, logger=logger)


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

