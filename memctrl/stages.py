"""The stage table: every stage of a run, as one entry each, and what each stage runs.

A :class:`Stage` says everything the pipeline needs to know about a stage: its name, whether this config runs it,
the heads it makes, the config keys its artifacts depend on, the artifacts of earlier stages it reads, the files it
writes (what ``restart_stage`` discards and what ``state.json`` records, with sizes and hashes, when it finishes)
and the function that runs it. ``memctrl.train.train`` is a loop over :data:`STAGES`; adding a stage is adding an
entry (``register``), as ``tests/test_train.py`` shows with a toy one.

Stages, in order: ``agent`` (an own-agent run trains BabyAI-EB's neural agent first), ``expert`` (the expert's
labelled steps), ``offline`` (BCE heads), ``counterfactual`` (when on), ``online`` (REINFORCE, or counterfactual
policy iteration) and ``eval``. Paths come from :class:`memctrl.rundir.RunDir`.
"""

from __future__ import annotations

import json
import shutil
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict
from torchrl.modules import MLP, ValueOperator
from tqdm import tqdm

from collectors.expert import ExpertBuffer, collect_expert_episodes
from collectors.online import MemoryEnvFactory, make_online_collector, shutdown_collector
from losses import MemoryBCELoss, MemoryReinforceLoss
from memctrl.agent.pretrain import pretrain
from memctrl.checkpoint import atomic_write_text, load_checkpoint, save_checkpoint
from memctrl.evaluation import evaluate_methods
from memctrl.factories import log_metrics, make_embodied_env, make_expert, make_memory_env, needs_images
from memctrl.heads import MemoryHead, fit_bce, make_memory_actor
from memctrl.methods import METHODS, trained_by
from memctrl.parallel import run_jobs
from memctrl.policy_iteration import run_policy_iteration, save_head
from memctrl.rundir import RunDir, config_values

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


def offline_heads(cfg: DictConfig) -> list[str]:
    """The heads the offline stage trains: one per label rule in ``expert.labels``."""
    return [name for name in trained_by("offline") if METHODS[name].labels in cfg.expert.labels]


def stage_seed(seed: int, stage: str) -> int:
    """The torch seed ``stage`` starts from: a fixed function of the run's seed and the stage's name."""
    return zlib.crc32(f"{seed}/{stage}".encode())


# ---------------------------------------------------------------------------------------------------- agent
def run_agent(cfg: DictConfig, backbone: Any, run: RunDir, logger: Any) -> None:
    """Train (or resume) the agent MemCtrl trains itself into ``<output_dir>/agent``."""
    pretrain(cfg.pretrain, run.root, seed=cfg.seed, progress=cfg.progress)


# --------------------------------------------------------------------------------------------------- expert
def expert_files(cfg: DictConfig, run: RunDir) -> list[Path]:
    # not expert/cache: an API expert's cached answers cost money and stay valid
    return [run.expert_chunks, run.expert / "buffer", run.expert / "texts.jsonl", run.expert / "stats.json"]


def run_expert(cfg: DictConfig, backbone: Any, run: RunDir, logger: Any) -> ExpertBuffer:
    """Roll out the expert on every subset's train split into ``<output_dir>/expert``.

    Episodes are collected in chunks of ``checkpoint.expert_chunk``, each written atomically and seeded by its
    position, so a killed run resumes at the first missing chunk and every episode lands exactly once.
    """
    n, size = cfg.expert.episodes_per_subset, cfg.checkpoint.expert_chunk
    chunks = [(i, subset, c, first, min(size, n - first), run.expert_chunk(i, c))
              for i, subset in enumerate(cfg.subsets) for c, first in enumerate(range(0, n, size))]  # fmt: skip
    missing = [job for job in chunks if not job[-1].is_file()]
    run_jobs(cfg, collect_expert_chunk, missing, backbone)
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
    cfg: DictConfig, backbone: Any, i: int, subset: str, c: int, first: int, count: int, path: Path
) -> None:
    """Expert chunk ``c`` of subset ``i``: ``count`` episodes seeded by the chunk's position, saved atomically."""
    seed = cfg.seed * 1_000_003 + i * 10_007 + c
    env = make_embodied_env(cfg.env, eval_set=subset, split="train", render=needs_images(cfg))
    data, rows, stats = collect_expert_episodes(
        env, make_expert(cfg, RunDir(cfg.output_dir), seed=seed), backbone, num_episodes=count,
        seed=seed, episode_offset=i * cfg.expert.episodes_per_subset + first, subset_id=i,
        horizon=cfg.memory.horizon, label_rules=list(cfg.expert.labels), progress=cfg.progress,
    )  # fmt: skip
    save_checkpoint(path, {"data": data.to_dict(), "rows": rows, "stats": stats, "subset": subset})


# -------------------------------------------------------------------------------------------------- offline
def head_files(cfg: DictConfig, run: RunDir, stage: str) -> list[Path]:
    heads = stage_heads(cfg, stage)
    return [*(run.checkpoint(name) for name in heads), *(run.head(name) for name in heads)]


def run_offline(cfg: DictConfig, backbone: Any, run: RunDir, logger: Any) -> dict[str, MemoryHead]:
    """Train one head with BCE on the expert buffer per label rule in ``expert.labels`` (``head_<rule>``)."""
    return {name: train_offline_head(cfg, backbone, run, logger, name) for name in offline_heads(cfg)}


def train_offline_head(cfg: DictConfig, backbone: Any, run: RunDir, logger: Any, name: str) -> MemoryHead:
    """``name`` (an offline head) trained with BCE on class-balanced samples of its label rule; resumable."""
    buffer = ExpertBuffer.load(run.expert, batch_size=cfg.offline.batch_size, label_key=f"label_{METHODS[name].labels}",
                               seed=cfg.seed, in_memory=True)  # fmt: skip
    buffer.balance()
    head = MemoryHead(backbone.embedding_dim, hidden_dim=cfg.offline.hidden_dim)
    loss_module = MemoryBCELoss(make_memory_actor(head), class_weight="none")  # the sampler balances
    optimizer = torch.optim.Adam(loss_module.parameters(), lr=cfg.offline.lr)
    checkpoint = run.checkpoint(name)
    first = _resume(checkpoint, "offline", head, optimizer, buffer.generator)

    def on_step(step: int, out: TensorDict) -> None:
        if step % 50 == 0 or step == cfg.offline.steps - 1:
            log_metrics(logger, {f"train/{name}_loss": out["loss_bce"].item(),
                                 f"train/{name}_accuracy": out["accuracy"].item()}, step)  # fmt: skip
        if (step + 1) % cfg.checkpoint.offline_every == 0:
            _save(checkpoint, head, optimizer, step + 1, buffer.generator)

    fit_bce(loss_module, optimizer, buffer.sample, steps=range(first, cfg.offline.steps), name=f"offline/{name}",
            progress=cfg.progress, on_step=on_step, checkpoint=checkpoint)  # fmt: skip
    head.save_pretrained(run.head(name))
    return head


# ------------------------------------------------------------------------------------------- counterfactual
def run_counterfactual(cfg: DictConfig, backbone: Any, run: RunDir, logger: Any) -> None:
    run_policy_iteration(cfg, backbone, run.root, logger, rounds=1)
    save_head(run.counterfactual_round(0), run.head("head_counterfactual"))


# --------------------------------------------------------------------------------------------------- online
def online_keys(cfg: DictConfig) -> tuple[str, ...]:
    if cfg.online.algorithm == "counterfactual":  # the counterfactual episodes and fits, for every round
        return (*_COUNTERFACTUAL_KEYS, "online.algorithm", "online.init")
    return _ONLINE_KEYS


def online_inputs(cfg: DictConfig, run: RunDir) -> dict[str, Path]:
    if cfg.online.algorithm == "counterfactual":  # round 0: the counterfactual stage's
        return {run.relative(run.counterfactual_round(0)): run.counterfactual_round(0)}
    if cfg.online.init != "scratch":
        return {run.relative(run.head(cfg.online.init)): run.head(cfg.online.init)}
    return {}


def online_files(cfg: DictConfig, run: RunDir) -> list[Path]:
    # counterfactual policy iteration's rounds after the first
    return [*head_files(cfg, run, "online"), run.policy_iteration]


def run_online(cfg: DictConfig, backbone: Any, run: RunDir, logger: Any) -> MemoryHead:
    if cfg.online.algorithm == "counterfactual":
        run_policy_iteration(cfg, backbone, run.root, logger, rounds=cfg.counterfactual.rounds)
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
            bar.update(1)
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
    "agent", run_agent, keys=lambda cfg: ("seed", "pretrain"), files=lambda cfg, run: [run.agent, run.pretrain],
    enabled=trains_own_agent, backbone=False,
))  # fmt: skip
register(Stage(
    "expert", run_expert,
    keys=lambda cfg: ("seed", "subsets", "backbone", "env", "-env.num_envs", "expert", "memory.horizon",
                      "checkpoint.expert_chunk"),
    inputs=lambda cfg, run: {"agent": run.agent / "model.safetensors"} if trains_own_agent(cfg) else {},
    files=expert_files,
))  # fmt: skip
register(Stage(
    "offline", run_offline, keys=lambda cfg: ("seed", "offline", "expert.labels"),
    heads=offline_heads, inputs=lambda cfg, run: {"expert/buffer": run.expert / "buffer"},
    files=lambda cfg, run: head_files(cfg, run, "offline"),
))  # fmt: skip
register(Stage(
    # round 0 only: the random gate's episodes and the head fitted on them
    "counterfactual", run_counterfactual,
    keys=lambda cfg: (*_COUNTERFACTUAL_KEYS, "-counterfactual.rounds", "-counterfactual.round_eval_episodes"),
    heads=lambda cfg: trained_by("counterfactual"),
    files=lambda cfg, run: [*head_files(cfg, run, "counterfactual"), run.counterfactual_round(0)],
    enabled=lambda cfg: cfg.counterfactual.episodes_per_subset > 0,
))  # fmt: skip
register(Stage(
    "online", run_online, keys=online_keys,
    heads=lambda cfg: [n for n in trained_by("online") if METHODS[n].algorithm == cfg.online.algorithm],
    inputs=online_inputs, files=online_files,
))  # fmt: skip
register(Stage(
    # each method's result is cached under its own key (memctrl.evaluation.cache_key)
    "eval", run_eval, keys=lambda cfg: (),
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

