"""Evaluate methods (``memctrl.methods``: rule gates, learned heads, controls) on every subset, and report them.

The evaluation library; its command line is ``memctrl.evaluate``. ``python -m memctrl.evaluate output_dir=runs/x`` evaluates ``eval.methods`` with the heads saved under
``runs/x/heads`` and writes ``runs/x/evaluate/results.{json,md}`` (the training run's own ``results.json`` is left
as it is); ``'eval.methods=[none,head_rl]'`` or ``memory.horizon=4`` narrow or change it, and ``eval.split=val``
plays BabyAI-EB's held-out validation split (into ``runs/x/evaluate_val/``). The ``eval`` stage of
``memctrl.train`` calls :func:`evaluate_methods`.

Each method's summary is cached in ``<output_dir>/eval/<split>_<horizon>/<method>.json`` under a key made of
everything that can change it (:func:`cache_key`): the gate and its head file's content hash, the backbone, env,
memory, reward and eval settings, the seed and the split. A cached summary is reused only when its key matches;
otherwise the method is evaluated again and the file replaced. Its episodes are written in EmbodiedBench's format
and layout beside it, ``running/<env>/<model>_<method>/<eval_set>/results/`` (``RunDir.eb_results``, with
EmbodiedBench's subset names), where EmbodiedBench's own summarizer reads them.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from memctrl.backbones.base import Backbone
from memctrl.checkpoint import CheckpointError, atomic_write_text, file_digest
from memctrl.envs.eb_results import summarize_results, write_episode_result
from memctrl.envs.embodiedbench import eb_subset_name
from memctrl.envs.memory_env import MemoryControlEnv
from memctrl.factories import log_metrics, make_backbone, make_memory_env, make_method_gate
from memctrl.gates import rate_after_first
from memctrl.methods import METHODS, evaluation_order
from memctrl.metrics import EpisodeRecord, paired_comparisons, summarize
from memctrl.parallel import run_jobs, worker_pool
from memctrl.progress import StageProgress
from memctrl.report import training_protocol, write_results
from memctrl.rundir import RunDir, RunState, digest, local_model_dir

log = logging.getLogger(__name__)
# The config blocks whose values change what an evaluated gate scores.
CACHE_BLOCKS = ("backbone", "env", "memory", "reward", "subsets", "seed")
CACHE_EVAL_KEYS = ("episodes", "split", "num_envs", "novelty_threshold")


def evaluate_methods(
    cfg: DictConfig, *, backbone: Backbone | None = None, logger: Any = None, report_dir: Path | None = None
) -> dict[str, Any]:
    """Evaluate ``cfg.eval.methods`` (and the horizon sweep ``cfg.eval.horizons``) and write ``results.json`` /
    ``results.md`` under ``report_dir`` (default: the output directory). Returns the results."""
    run = RunDir(cfg.output_dir)
    backbone = backbone if backbone is not None else make_backbone(cfg.backbone)
    methods = list(cfg.eval.methods)
    # The sweep's columns: the training horizon (already evaluated first) among the swept ones, in order.
    horizons = list(cfg.eval.horizons)
    if horizons and cfg.memory.horizon not in horizons:
        horizons = sorted(horizons + [cfg.memory.horizon], key=lambda h: float("inf") if h is None else h)
    swept_methods = methods if cfg.eval.sweep_methods is None else list(cfg.eval.sweep_methods)
    per_method = len(cfg.subsets) * cfg.eval.episodes
    total = per_method * (len(methods) + len(swept_methods) * len(horizons))
    with StageProgress("eval", total, enabled=cfg.progress) as bar:
        results: dict[str, Any] = {"methods": _evaluate(cfg, backbone, methods, run, bar)}
        sweep = {}
        for horizon in horizons:
            swept = OmegaConf.merge(cfg, {"memory": {"horizon": horizon}})
            key = "unlimited" if horizon is None else str(horizon)
            sweep[key] = _evaluate(swept, backbone, swept_methods, run, bar)
    paired = paired_comparisons(results["methods"])  # each head against its rivals, episode by episode
    if paired:
        results["paired"] = paired
    if sweep:
        results["sweep"] = sweep
    results["protocol"] = training_protocol(cfg.env)  # what the heads trained on: held-out or the paper's
    results["config"] = OmegaConf.to_container(cfg, resolve=True)
    # What produced the heads (each training stage's settings, from state.json) and these numbers.
    results["trained_with"] = {name: record["config"] for name, record in RunState(run.root).stages.items()
                               if name != "eval"}  # fmt: skip
    results["provenance"] = provenance(cfg)
    write_results(results, report_dir or run.root, cfg.subsets)
    for name, metrics in results["methods"].items():
        log_metrics(logger, {f"eval/{name}_success": metrics["success"]["avg"],
                             f"eval/{name}_kept_fraction": metrics["kept_fraction"]}, 0)  # fmt: skip
    return results


def cache_key(cfg: DictConfig, method: str, keep_rate: float | None) -> str:
    """A digest of everything that can change ``method``'s evaluation under ``cfg``."""
    spec = METHODS[method]
    resolved = OmegaConf.to_container(cfg, resolve=True)
    parts: dict[str, Any] = {name: resolved[name] for name in CACHE_BLOCKS}
    parts["eval"] = {key: cfg.eval[key] for key in CACHE_EVAL_KEYS}
    parts["workers"] = cfg.collector.num_workers  # the random controls' draws restart per worker job
    parts["method"] = {"name": method, "gate": spec.gate, "keep_rate": keep_rate}
    if (model_dir := local_model_dir(cfg.backbone)) is not None:  # the agent's content, not only its path
        parts["backbone_files"] = digest(model_dir)
    if spec.kind == "head":
        head_dir = RunDir(cfg.output_dir).head(method)
        parts["head"] = {name: file_digest(head_dir / name) for name in ("config.json", "model.safetensors")}
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()


def _evaluate(
    cfg: DictConfig, backbone: Backbone, methods: list[str], run: RunDir, bar: StageProgress
) -> dict[str, dict]:
    """Every method at ``cfg.memory.horizon``; each summary is cached as it finishes (resumable). ``bar`` counts
    the episodes played (a cached method's at once).

    A method evaluated again gets a new result directory whole: its EmbodiedBench-format episodes are written into
    ``.<model>_<method>.partial`` beside ``RunDir.eb_results`` and moved into place when the method finishes, so no
    episode file or summary of an earlier evaluation survives beside the new ones."""
    tag = "unlimited" if cfg.memory.horizon is None else f"h{cfg.memory.horizon}"
    tag = tag if cfg.eval.split == "eval" else f"{cfg.eval.split}_{tag}"
    out: dict[str, dict] = {}
    with worker_pool(cfg) as pool:  # one set of workers for every method
        for method in evaluation_order(methods):  # a random control copies its head's keep rate: heads go first
            keep_rate = control_keep_rate(method, out)
            key = cache_key(cfg, method, keep_rate)
            path = run.eval_cache(tag) / f"{method}.json"
            final = run.eb_results(tag, cfg.env.kind, eb_model_name(cfg.backbone), method)
            cached = _read_cached(path)
            # A summary goes with its episode files: one without them (an older layout's run) is evaluated again.
            if cached is not None and cached.get("key") == key and final.is_dir():
                out[method] = cached["summary"]
                bar.update(len(cfg.subsets) * cfg.eval.episodes)
                continue
            if cached is not None:
                log.info("re-evaluating %s: %s was computed with other settings or another head, or its episode "
                         "files are not at %s", method, path, final)  # fmt: skip
            staging = final.with_name(f".{final.name}.partial")
            shutil.rmtree(staging, ignore_errors=True)  # a killed evaluation's leftovers
            if cfg.collector.num_workers > 1:
                jobs = [(method, keep_rate, [subset], staging) for subset in cfg.subsets]
            else:
                jobs = [(method, keep_rate, list(cfg.subsets), staging)]
            sizes = [len(job[2]) * cfg.eval.episodes for job in jobs]
            parts = run_jobs(cfg, evaluate_method, jobs, backbone, on_episode=bar.tick, sizes=sizes, on_done=bar.update,
                             pool=pool)
            records = [r for part in parts for r in part]
            out[method] = summarize(records, cfg.subsets)
            path.unlink(missing_ok=True)  # never a summary beside the directory of another evaluation
            shutil.rmtree(final, ignore_errors=True)
            os.replace(staging, final)
            atomic_write_text(path, json.dumps({"key": key, "summary": out[method]}))
    return {m: out[m] for m in methods}


def eb_model_name(backbone: Any) -> str:
    """The ``<model>`` of EmbodiedBench's ``running/eb_<env>/<model>_<exp_name>``: the model's name after its last
    ``/`` (its evaluators' ``model_name.split('/')[-1]``), or ``planner`` for BabyAI-EB's stand-in."""
    return Path(str(backbone.model)).name if backbone.kind == "hf" else backbone.kind


def control_keep_rate(method: str, summaries: dict[str, dict]) -> float | None:
    """The keep probability a random control plays at, from the summary of the head it copies (its kept fraction,
    lowered by ``rate_after_first`` for the steps after the first when the control always keeps the first);
    ``None`` for a method that copies no head."""
    spec = METHODS[method]
    if spec.copies is None:
        return None
    source = summaries[spec.copies]
    if spec.gate == "random_first":
        return rate_after_first(source["kept_fraction"], source["steps"])
    return source["kept_fraction"]


def _read_cached(path: Path) -> dict | None:
    if not path.is_file():
        return None
    try:
        cached = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CheckpointError(
            f"cached evaluation {path} is corrupt ({err}). Nothing was changed. Delete it, or rerun with "
            f"restart_stage=eval, to evaluate again"
        ) from err
    return cached if isinstance(cached, dict) and "summary" in cached else {}  # {}: an old, unkeyed cache


def evaluate_method(
    cfg: DictConfig, backbone: Backbone, method: str, keep_rate: float | None, subsets: list[str], results_dir: Path,
    on_episode: Callable[[], None] | None = None,
) -> list[EpisodeRecord]:
    """One evaluation method on ``subsets`` (a job for ``run_jobs``)."""
    gate = make_method_gate(cfg, method, embedding_dim=backbone.embedding_dim, keep_rate=keep_rate)
    return evaluate_gate(cfg, gate, backbone, subsets=subsets, num_episodes=cfg.eval.episodes,
                         ask_agent_keep=METHODS[method].ask_agent_keep, on_episode=on_episode,
                         results_dir=results_dir)  # fmt: skip


def evaluate_gate(
    cfg: Any,
    gate: TensorDictModuleBase,
    backbone: Backbone,
    *,
    subsets: Sequence[str],
    num_episodes: int,
    ask_agent_keep: bool = False,
    on_episode: Callable[[], None] | None = None,
    results_dir: Path | None = None,
) -> list[EpisodeRecord]:
    """Play the first ``num_episodes`` episodes of ``cfg.eval.split`` of every subset with ``gate`` deciding b.

    The horizon is ``cfg.memory.horizon``. Each episode index is counted once; sub-episodes that wrap past the
    last index are dropped. The backbone is reseeded per subset, so every gate meets the same random numbers.
    With ``results_dir``, every episode is also written in EmbodiedBench's own format,
    ``<results_dir>/<eval_set>/results/episode_{i}_final_res.json`` (``eval_set``: EmbodiedBench's name of the
    subset, ``eb_subset_name``), with a ``summary.json`` per subset.
    """
    records: list[EpisodeRecord] = []
    for subset in subsets:
        # Every gate meets the same agent randomness on a subset, whichever process plays it.
        backbone.reseed(cfg.seed + list(cfg.subsets).index(subset))
        env = make_memory_env(cfg, backbone=backbone, eval_set=subset, split=cfg.eval.split, episodes="sequential",
                              ask_agent_keep=ask_agent_keep, num_envs=min(cfg.eval.num_envs, num_episodes))  # fmt: skip
        available = int(env.envs[0].number_of_episodes)
        if num_episodes > available:
            env.close()
            raise ValueError(
                f"eval.episodes={num_episodes} but the {subset!r} {cfg.eval.split} split holds {available} episodes; "
                f"choose eval.episodes in [1, {available}]"
            )
        eval_set = eb_subset_name(cfg.env.kind, subset)
        subset_dir = None if results_dir is None else results_dir / eval_set / "results"
        records.extend(play_episodes(env, gate, subset, num_episodes, on_episode=on_episode,
                                     results_dir=subset_dir))  # fmt: skip
        if subset_dir is not None:
            summarize_results(subset_dir)
        env.close()
    return records


def play_episodes(
    env: MemoryControlEnv,
    gate: TensorDictModuleBase,
    subset: str,
    num_episodes: int,
    *,
    on_episode: Callable[[], None] | None = None,
    results_dir: Path | None = None,
) -> list[EpisodeRecord]:
    """Play episodes ``0 .. num_episodes - 1`` of a ``MemoryControlEnv`` (built with ``episodes="sequential"``)
    with ``gate`` deciding b deterministically; one ``EpisodeRecord`` per episode, in episode order.

    Any ``MemoryControlEnv`` works, over any embodied env: this is the loop ``evaluate_gate`` runs per subset.
    """
    batch = env.batch_size[0]
    done_episodes: dict[int, EpisodeRecord] = {}
    steps, kept, invalid = [0] * batch, [0] * batch, [0] * batch
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.reset()
        while len(done_episodes) < num_episodes:
            td = gate(td)
            td, td_next = env.step_and_maybe_reset(td)
            nxt = td["next"]
            for k in range(batch):
                steps[k] += 1
                kept[k] += int(td["action"][k].item() > 0.5)
                invalid[k] += int(nxt["action_valid"][k].item() < 0.5)
                if nxt["done"][k].item():
                    index = int(td["episode_index"][k].item())
                    if index < num_episodes and index not in done_episodes:
                        done_episodes[index] = EpisodeRecord(
                            subset, index, bool(nxt["task_success"][k].item() > 0.5), steps[k], kept[k], invalid[k]
                        )
                        if on_episode is not None:
                            on_episode()
                        if results_dir is not None:
                            write_episode_result(results_dir, index, env.finished_infos[k])
                    steps[k] = kept[k] = invalid[k] = 0
            td = td_next
    return [done_episodes[i] for i in sorted(done_episodes)]


def provenance(cfg: DictConfig) -> dict[str, Any]:
    """What produced a result: the code's commit, the library versions, the CPU kernels torch picked, the thread
    count and the seed. Float kernels differ across CPU capabilities, so a learned head is exact only on a machine
    of the same capability (README, "What is exact")."""
    import platform
    import subprocess
    from importlib.metadata import PackageNotFoundError, version

    def package(name: str) -> str | None:
        try:
            return version(name)
        except PackageNotFoundError:
            return None

    root = Path(__file__).resolve().parents[1]
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=10, check=True).stdout.strip()  # fmt: skip
        dirty = bool(subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                                    capture_output=True, text=True, timeout=10).stdout.strip())  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        commit, dirty = None, None  # an installed copy, not a checkout
    return {
        "commit": commit,
        "uncommitted_changes": dirty,
        "versions": {name: package(name) for name in ("torch", "torchrl", "tensordict", "transformers", "memctrl")},
        "python": platform.python_version(),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "torch_threads": torch.get_num_threads(),
        "seed": cfg.seed,
        # the local checkpoint's content (None for a hub id or the planner): the agent itself, not its path
        "backbone_digest": digest(model_dir) if (model_dir := local_model_dir(cfg.backbone)) else None,
    }
