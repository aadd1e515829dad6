"""Per-episode results in EmbodiedBench's own format, so MemCtrl's numbers go through EmbodiedBench's tooling.

EmbodiedBench's evaluators (``evaluator/eb_{alfred,habitat}_evaluator.py`` at ``b247936``) write
``results/episode_{i}_final_res.json`` per episode and ``summarize_result.average_json_values`` averages them into
``results/summary.json``. ``episode_result`` rebuilds the evaluator's dict from the per-step ``info`` dicts an
EmbodiedBench adapter returned, with the evaluator's values:

* ``reward`` is the mean over env steps and ``-1`` plans (an empty plan adds nothing; no entry at all gives NaN,
  as ``np.mean([])`` does there); ``num_invalid_actions`` counts ``-1`` plans and failed env steps;
* ``task_success``, ``task_progress`` (and Habitat's ``subgoal_reward``) come from the step that ended the
  episode, and are 0 when that was a ``-1`` or ``-2`` plan: the evaluator's placeholder info then reads them from
  its ``episode_info``, which holds none yet;
* ``planner_output_error`` counts output-format errors only (``info["output_format_error"]``); a plan that
  parses but names no available action is an invalid action, not an output error;
* ``episode_elapsed_seconds`` is what EmbodiedBench writes (``info["eb_episode_elapsed_seconds"]``): a one-element
  list after an EB-Habitat env step (its env returns a 1-tuple), otherwise a float;
* the file of episode ``i`` is ``episode_{info["eb_episode"]}`` (``i + 1``, or ``selected_indexes[i] + 1`` for
  ALFRED), EmbodiedBench's name for it.

Two counts mean what MemCtrl's loop makes them: ``planner_steps`` defaults to the steps whose info says
``planner_call`` (``MemoryControlEnv`` marks each: every step with ``env.loop: memctrl``; with ``eb`` the steps
that asked the agent for a plan, as EmbodiedBench counts its planner calls); a step info without that key counts as
one. An episode the simulator ended by failing (``info["simulator_error"]``) also records that error.

``summarize_results`` writes ``summary.json`` exactly as EmbodiedBench v0 does (the mean ``task_progress``, indent
4) and MemCtrl's richer summary as ``<subset>/memctrl_summary.json``, one folder up: EmbodiedBench's summarizer
averages every ``*.json`` under ``results/`` (three levels deep), so any other JSON file there would enter its mean.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from memctrl.envs.embodiedbench import EMPTY_PLAN_ID, INVALID_PLAN_ID

# The keys of EmbodiedBench's episode_{i}_final_res.json (EB-Habitat adds subgoal_reward).
EB_RESULT_KEYS = (
    "reward",
    "num_invalid_actions",
    "empty_plan",
    "instruction",
    "task_success",
    "task_progress",
    "num_steps",
    "planner_steps",
    "planner_output_error",
    "num_invalid_action_ratio",
    "episode_elapsed_seconds",
)
SUMMARY_FILE = "summary.json"  # EmbodiedBench's, in results/
MEMCTRL_SUMMARY_FILE = "memctrl_summary.json"  # ours, beside results/
EB_SUMMARY_KEY = "task_progress"  # average_json_values' default selected_key at b247936


def _is_plan(info: dict[str, Any]) -> bool:
    """A step that executed nothing in the simulator: a -1 or -2 plan, or a step the simulator failed."""
    return info["action_id"] in (INVALID_PLAN_ID, EMPTY_PLAN_ID) or "simulator_error" in info


def episode_result(
    step_infos: Sequence[dict[str, Any]],
    *,
    planner_steps: int | None = None,
) -> dict[str, Any]:
    """EmbodiedBench's per-episode result dict from the ``info`` of every step of one episode.

    Args:
        step_infos: the ``info`` dicts ``env.step`` returned, in order; each needs ``reward``, ``task_success``,
            ``task_progress``, ``last_action_success``, ``env_step``, ``instruction``, ``action_id`` and
            ``episode_elapsed_seconds``.

    Keyword Args:
        planner_steps: planner calls in the episode; defaults to the steps whose info has ``planner_call`` true
            or no such key.
    """
    if not step_infos:
        raise ValueError("episode_result needs the info of at least one step")
    last = step_infos[-1]
    rewards = [float(info["reward"]) for info in step_infos
               if info["action_id"] != EMPTY_PLAN_ID and "simulator_error" not in info]  # fmt: skip
    num_invalid = sum(
        info["action_id"] == INVALID_PLAN_ID
        or (not _is_plan(info) and float(info["last_action_success"]) == 0.0)
        for info in step_infos
    )
    num_steps = int(last["env_step"])
    # The evaluator's placeholder info after a -1/-2 plan reads these from episode_info, which has none yet: 0.
    placeholder = last["action_id"] in (INVALID_PLAN_ID, EMPTY_PLAN_ID)
    result = {
        "reward": sum(rewards) / len(rewards) if rewards else math.nan,
        "num_invalid_actions": num_invalid,
        "empty_plan": int(any(info["action_id"] == EMPTY_PLAN_ID for info in step_infos)),
        "instruction": last["instruction"],
        "task_success": 0 if placeholder else float(last["task_success"]),
        "task_progress": 0 if placeholder else float(last["task_progress"]),
        "num_steps": num_steps,
        "planner_steps": (sum(bool(info.get("planner_call", True)) for info in step_infos)
                          if planner_steps is None else planner_steps),  # fmt: skip
        "planner_output_error": sum(bool(info.get("output_format_error")) for info in step_infos),
        # EmbodiedBench's ratio: invalid plans count in the numerator without an env step, so it can pass 1.
        "num_invalid_action_ratio": num_invalid / num_steps if num_steps > 0 else 0,
        # EmbodiedBench's value and type (EB-Habitat: [seconds] after an env step); other envs give a float.
        "episode_elapsed_seconds": last.get(
            "eb_episode_elapsed_seconds", float(last["episode_elapsed_seconds"])
        ),
    }
    if any("subgoal_reward" in info for info in step_infos):  # EB-Habitat
        result["subgoal_reward"] = 0 if placeholder else float(last.get("subgoal_reward", 0.0))
    if "simulator_error" in last:
        result["simulator_error"] = last["simulator_error"]
    return result


def _atomic_write(path: Path, text: str) -> None:
    # A crash mid-write never leaves a half-written file, nor touches the episodes already written.
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def write_episode_result(
    results_dir: str | Path, episode_index: int, step_infos: Sequence[dict[str, Any]], **kwargs: Any
) -> Path:
    """Write the episode's ``episode_{i}_final_res.json`` under ``results_dir``; returns its path.

    Args:
        results_dir: the folder (one per subset, as in EmbodiedBench: ``.../<eval_set>/results``).
        episode_index: the 0-based index of the episode (``env.current_episode_index``); the file is named by
            ``info["eb_episode"]`` when the infos carry it (EmbodiedBench adapters), else ``episode_index + 1``.
        step_infos: the episode's step infos, as for ``episode_result``.
        **kwargs: ``episode_result``'s keyword arguments.
    """
    number = int(step_infos[-1].get("eb_episode", episode_index + 1)) if step_infos else episode_index + 1
    path = Path(results_dir) / f"episode_{number}_final_res.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    _atomic_write(path, json.dumps(episode_result(step_infos, **kwargs), ensure_ascii=False))
    return path


def summarize_results(results_dir: str | Path) -> dict[str, Any]:
    """Write EmbodiedBench's ``summary.json`` in ``results_dir`` and MemCtrl's summary beside the folder.

    ``summary.json`` is ``{"task_progress": mean}`` as ``average_json_values(results_dir,
    output_file='summary.json')`` writes it at ``b247936``. ``../memctrl_summary.json`` (returned) holds
    ``success_rate`` (mean ``task_success``), ``num_episodes``, ``empty_plan_episodes``,
    ``simulator_failures`` and the mean of every numeric key (NaN rewards left out of ``reward``'s mean).
    """
    results_dir = Path(results_dir)
    files = sorted(results_dir.glob("episode_*_final_res.json"), key=lambda f: int(f.name.split("_")[1]))
    if not files:
        raise FileNotFoundError(f"no episode_*_final_res.json under {results_dir}")
    # average_json_values reads a one-element list as its element (EB-Habitat's episode_elapsed_seconds): so do we.
    results = [{key: value[0] if isinstance(value, list) and len(value) == 1 else value
                for key, value in json.loads(f.read_text(encoding="utf-8")).items()} for f in files]  # fmt: skip
    total = 0.0
    for r in results:
        total += r[EB_SUMMARY_KEY]
    _atomic_write(results_dir / SUMMARY_FILE, json.dumps({EB_SUMMARY_KEY: total / len(results)}, indent=4))
    summary: dict[str, Any] = {}
    for key, value in results[0].items():
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            values = [float(r[key]) for r in results if key in r and not math.isnan(float(r[key]))]
            summary[key] = sum(values) / len(values) if values else math.nan
    summary["success_rate"] = summary["task_success"]
    summary["num_episodes"] = len(results)
    summary["empty_plan_episodes"] = sum(int(r["empty_plan"]) for r in results)
    summary["simulator_failures"] = sum("simulator_error" in r for r in results)
    _atomic_write(results_dir.parent / MEMCTRL_SUMMARY_FILE, json.dumps(summary, indent=2))
    return summary
