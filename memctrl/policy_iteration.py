"""Counterfactual labels and counterfactual policy iteration: μ learned from what keeping a step actually changed.

Round r collects ``counterfactual.episodes_per_subset`` train episodes of every subset under a behaviour gate
and branches every keep decision (``collectors.counterfactual``): round 0 under a random gate at
``counterfactual.behaviour_rate``, each later round under the head of the round before, sampled. The head of
round r is then fitted from scratch, with ``MemoryBCELoss`` on ``1[Δ > 0]`` weighted by ``|Δ|`` (``zero_weight``
for Δ = 0), on the samples of rounds 0..r (aggregated, so a later round adds the states its head visits rather
than forgetting the others). Two weightings, equal in expectation:

- ``weighting: priority``: draw samples with probability ∝ weight, unweighted BCE (lower variance: a sample
  whose Δ is 0 and whose weight is 0 is never drawn);
- ``weighting: loss``: uniform draws, BCE times each sample's weight.

The ``counterfactual`` stage runs round 0 and saves its head as ``head_counterfactual``; ``online.algorithm:
counterfactual`` runs ``counterfactual.rounds`` rounds (round 0 is the stage's, reused) and saves the last head as
``head_cpi``. Everything lives under ``<output_dir>/counterfactual/``: ``round_<r>/`` (the buffer, the round's
stats and ``delta_table.md``: mean Δ by kind of step, its head) for round 0, and ``cpi/`` for policy iteration:
``round_<r>/`` for the later rounds, ``rounds.json`` (per round: success, keep rate and the fraction of decisions
with Δ ≠ 0 of the behaviour gate's episodes, and, with ``round_eval_episodes``, its head's val success and keep
rate) and ``rounds.png``.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from collectors.counterfactual import (
    CounterfactualCollector,
    KeepProbability,
    collect_counterfactual_episodes,
    delta_table,
    head_behaviour,
    random_behaviour,
)
from collectors.expert import ExpertBuffer
from losses import MemoryBCELoss
from memctrl.checkpoint import atomic_write_text
from memctrl.errors import ConfigError
from memctrl.factories import log_metrics, make_embodied_env, needs_images
from memctrl.heads import MemoryHead, fit_bce, make_memory_actor
from memctrl.progress import StageProgress
from memctrl.rundir import RunDir

LABEL_KEY = "label_counterfactual"


def round_dir(output_dir: Path, r: int) -> Path:
    """Round ``r``'s directory (``RunDir.counterfactual_round``)."""
    return RunDir(output_dir).counterfactual_round(r)


def run_policy_iteration(
    cfg: DictConfig, backbone: Any, output_dir: Path, logger: Any, *, rounds: int, stage: str = "counterfactual"
) -> MemoryHead:
    """Rounds ``0 .. rounds - 1``; returns the last round's head. A round whose head is saved is not redone.
    One progress display for ``stage`` counts every round's episodes (and its val episodes, with
    ``round_eval_episodes``).

    Its own torch random numbers (each head's initialisation is seeded by its round), so that the stages after it
    meet the same ones whether it ran or not.
    """
    block, subsets = cfg.counterfactual, len(cfg.subsets)
    per_round = subsets * (block.episodes_per_subset + (block.round_eval_episodes if rounds > 1 else 0))
    with torch.random.fork_rng(devices=[]), StageProgress(stage, rounds * per_round, enabled=cfg.progress) as bar:
        return _rounds(cfg, backbone, output_dir, logger, rounds, bar)


def _rounds(
    cfg: DictConfig, backbone: Any, output_dir: Path, logger: Any, rounds: int, bar: StageProgress
) -> MemoryHead:
    history: list[dict[str, Any]] = []
    head: MemoryHead | None = None
    for r in range(rounds):
        directory = round_dir(output_dir, r)
        gate = random_behaviour(cfg.counterfactual.behaviour_rate) if head is None else head_behaviour(head)
        if (directory / "stats.json").is_file():  # collected before: its episodes are done
            bar.update(len(cfg.subsets) * cfg.counterfactual.episodes_per_subset)
        stats = collect_round(cfg, backbone, directory, r, gate, on_episode=bar.tick)
        if (directory / "head" / "model.safetensors").is_file():
            head = MemoryHead.from_pretrained(directory / "head")
        else:
            torch.manual_seed(cfg.seed * 1_000_003 + r)
            data = load_rounds([round_dir(output_dir, k) for k in range(r + 1)])
            head = fit_head(cfg, data, backbone.embedding_dim)
            head.save_pretrained(directory / "head")
        if rounds > 1 and cfg.counterfactual.round_eval_episodes:
            stats |= evaluate_round(cfg, backbone, head, on_episode=bar.tick)
        history.append({"round": r, **{k: v for k, v in stats.items() if k != "delta_table"}})
        log_metrics(logger, {f"rollout/cpi_{k}": v for k, v in history[-1].items() if k != "round"}, r)
    if rounds > 1:
        from memctrl.plots import plot_rounds

        directory = RunDir(output_dir).policy_iteration
        atomic_write_text(directory / "rounds.json", json.dumps(history, indent=2))
        plot_rounds(history, directory / "rounds.png")
    # The agent's draws as built, so later stages meet the same random numbers. Only the planner has a seed of its
    # own; an HF agent decodes greedily and its reseed does nothing.
    backbone.reseed(cfg.backbone.get("seed", cfg.seed))
    return head


def collect_round(
    cfg: DictConfig, backbone: Any, directory: Path, r: int, gate: KeepProbability,
    on_episode: Callable[[], None] | None = None,
) -> dict[str, Any]:
    """Round ``r``'s branched episodes into ``directory`` (reused when already there); returns its stats."""
    if (directory / "stats.json").is_file():
        return json.loads((directory / "stats.json").read_text())
    block, parts, stats = cfg.counterfactual, [], []
    reward = {key: float(cfg.reward[key]) for key in ("success_weight", "valid_weight", "valid_offset")}
    for i, subset in enumerate(cfg.subsets):
        seed = (
            cfg.seed * 1_000_003 + r * 10_007 + i
        )  # the episodes and the common random numbers of (round, subset)
        env = make_embodied_env(cfg.env, eval_set=subset, split="train", render=needs_images(cfg))
        collector = CounterfactualCollector(env, backbone, horizon=cfg.memory.horizon, memory_rule=cfg.env.memory_rule,
                                            reward=reward, branch=block.branch, stop_on_rejoin=block.stop_on_rejoin,
                                            seed=seed)  # fmt: skip
        data, subset_stats = collect_counterfactual_episodes(
            collector, gate, num_episodes=block.episodes_per_subset, seed=seed,
            episode_offset=i * block.episodes_per_subset, subset_id=i, on_episode=on_episode,
        )  # fmt: skip
        parts.append(data)
        stats.append(subset_stats | {"env_steps": collector.env_steps, "agent_calls": collector.agent_calls})
    data = torch.cat(parts)
    buffer = ExpertBuffer(directory, capacity=max(1, len(data)), label_key=LABEL_KEY, seed=cfg.seed)
    buffer.extend(data)
    buffer.save()
    episodes = sum(s["episodes"] for s in stats)
    summary = {
        "success": sum(s["success"] * s["episodes"] for s in stats) / episodes,
        "keep_rate": float(data["keep"].mean()),
        "nonzero_delta": float((data["delta"] != 0).float().mean()),
        "samples": len(data),
        "env_steps": sum(s["env_steps"] for s in stats),
        "agent_calls": sum(s["agent_calls"] for s in stats),
    }
    table = delta_table(data)
    atomic_write_text(directory / "delta_table.md", delta_markdown(table))
    atomic_write_text(directory / "stats.json", json.dumps(summary | {"delta_table": table}, indent=2))
    return summary | {"delta_table": table}


def load_rounds(directories: list[Path]) -> TensorDict:
    """The branched samples saved under ``directories``, concatenated."""
    loaded = [ExpertBuffer.load(d, label_key=LABEL_KEY, in_memory=True) for d in directories]
    return torch.cat([b.storage[: len(b)] for b in loaded])


def fit_head(cfg: DictConfig, data: TensorDict, embedding_dim: int) -> MemoryHead:
    """A head fitted from scratch on the branched samples ``data`` (the ``offline`` steps, batch size and lr)."""
    buffer = ExpertBuffer(Path(cfg.output_dir), capacity=max(1, len(data)), batch_size=cfg.offline.batch_size,
                          label_key=LABEL_KEY, seed=cfg.seed, in_memory=True)  # fmt: skip
    data = data.clone()
    # |Δ| as collected; a step with Δ = 0 (label 0: keeping it changed nothing) weighs zero_weight.
    zero = data["delta"] == 0
    data["weight_counterfactual"] = torch.where(
        zero, cfg.counterfactual.zero_weight, data["weight_counterfactual"]
    )
    buffer.buffer.extend(data)
    weight = data["weight_counterfactual"].reshape(-1)  # (N,)
    if not bool((weight > 0).any()):
        raise ConfigError(
            "no counterfactual sample carries weight: every Δ was 0 and "
            "counterfactual.zero_weight is 0; collect more episodes or set counterfactual.zero_weight > 0"
        )
    by_priority = cfg.counterfactual.weighting == "priority"
    buffer.prioritize(weight if by_priority else (weight > 0).float())
    head = MemoryHead(embedding_dim, hidden_dim=cfg.offline.hidden_dim)
    loss_module = MemoryBCELoss(make_memory_actor(head), class_weight="none", sample_weight=not by_priority)
    optimizer = torch.optim.Adam(loss_module.parameters(), lr=cfg.offline.lr)
    fit_bce(loss_module, optimizer, buffer.sample, steps=range(cfg.offline.steps), name="counterfactual/fit")
    return head


def evaluate_round(
    cfg: DictConfig, backbone: Any, head: MemoryHead, on_episode: Callable[[], None] | None = None
) -> dict[str, float]:
    """The head's val success and keep rate (deterministic, ``round_eval_episodes`` per subset)."""
    from memctrl.gates import make_gate

    return val_rates(cfg, make_gate("head", head=head), backbone, episodes=cfg.counterfactual.round_eval_episodes,
                     on_episode=on_episode)  # fmt: skip


def val_rates(
    cfg: DictConfig, gate: Any, backbone: Any, *, episodes: int, on_episode: Callable[[], None] | None = None
) -> dict[str, float]:
    """``gate``'s success and keep rate on ``episodes`` val episodes per subset, played deterministically."""
    from memctrl.evaluation import evaluate_gate

    val = cfg.copy()
    val.eval.split = "val"
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        records = evaluate_gate(val, gate, backbone, subsets=list(cfg.subsets), num_episodes=episodes,
                                on_episode=on_episode)  # fmt: skip
    return {"val_success": sum(r.success for r in records) / len(records),
            "val_keep_rate": sum(r.kept for r in records) / max(1, sum(r.steps for r in records))}  # fmt: skip


def save_head(directory: Path, head_dir: Path) -> None:
    """Copy a round's head to ``heads/<name>``, where evaluation reads it."""
    shutil.rmtree(head_dir, ignore_errors=True)
    shutil.copytree(directory / "head", head_dir)


def delta_markdown(table: list[dict[str, Any]]) -> str:
    """The Δ table as markdown: one row per kind of step."""
    lines = ["| Kind of step | Steps | Mean Δ | Δ > 0 | Δ < 0 |", "|---|---|---|---|---|"]
    for row in table:
        if not row["count"]:  # a kind no step had: nothing to average
            lines.append(f"| {row['kind']} | 0 | – | – | – |")
            continue
        lines.append(f"| {row['kind']} | {row['count']} | {row['mean_delta']:+.3f} | {100 * row['positive']:.1f}% "
                     f"| {100 * row['negative']:.1f}% |")  # fmt: skip
    return "\n".join(lines) + "\n"
