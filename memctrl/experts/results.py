"""Per-episode results in EmbodiedBench's own format, so MemCtrl's numbers go through EmbodiedBench's tooling.

EmbodiedBench's evaluators write ``results/episode_{i}_final_res.json`` per episode (``i`` 1-based: the file for
dataset episode ``k`` is ``episode_{k+1}``) and average them with ``summarize_result.average_json_values``. The
success rate of a subset is the mean of ``task_success`` over its episodes; the paper's per-env score is the mean
over subsets. ``episode_result`` rebuilds the evaluator's dict from the per-step ``info`` dicts an embodied env
returned (``EBAlfredAdapter`` / ``EBHabitatAdapter`` infos carry everything it reads, ``reward`` included).

Two counts mean slightly different things than in EmbodiedBench, because MemCtrl makes one planner call per env
step and decodes by action name: ``planner_steps`` defaults to the number of agent steps, and
``planner_output_error`` to the number of plans that gave no executable action (``action_id == -1``: unreadable
JSON or no known action name), where EmbodiedBench counts JSON errors only. Pass either explicitly to override.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from memctrl.envs.embodiedbench import INVALID_PLAN_ID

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
SUMMARY_FILE = "summary.json"


def episode_result(
    step_infos: Sequence[dict[str, Any]],
    *,
    planner_steps: int | None = None,
    planner_output_error: int | None = None,
    empty_plan: bool = False,
) -> dict[str, Any]:
    """EmbodiedBench's per-episode result dict from the ``info`` of every step of one episode.

    Args:
        step_infos: the ``info`` dicts ``env.step`` returned, in order; each needs ``reward``, ``task_success``,
            ``task_progress``, ``last_action_success``, ``env_step``, ``instruction``, ``action_id`` and the last
            one ``episode_elapsed_seconds``.

    Keyword Args:
        planner_steps: planner calls in the episode; defaults to ``len(step_infos)``.
        planner_output_error: plans without an executable action; defaults to the steps with ``action_id == -1``.
        empty_plan: whether the episode was stopped by an empty plan (EmbodiedBench's ``-2``).
    """
    if not step_infos:
        raise ValueError("episode_result needs the info of at least one step")
    last = step_infos[-1]
    num_steps = int(last["env_step"])
    num_invalid = sum(float(info["last_action_success"]) == 0.0 for info in step_infos)
    result = {
        "reward": sum(float(info["reward"]) for info in step_infos) / len(step_infos),
        "num_invalid_actions": num_invalid,
        "empty_plan": int(empty_plan),
        "instruction": last["instruction"],
        "task_success": float(last["task_success"]),
        "task_progress": float(last["task_progress"]),
        "num_steps": num_steps,
        "planner_steps": len(step_infos) if planner_steps is None else planner_steps,
        "planner_output_error": (
            sum(info["action_id"] == INVALID_PLAN_ID for info in step_infos)
            if planner_output_error is None
            else planner_output_error
        ),
        # EmbodiedBench's ratio: invalid plans count in the numerator without an env step, so it can pass 1.
        "num_invalid_action_ratio": num_invalid / num_steps if num_steps > 0 else 0,
        "episode_elapsed_seconds": float(last["episode_elapsed_seconds"]),
    }
    subgoal = [info["subgoal_reward"] for info in step_infos if "subgoal_reward" in info]
    if subgoal:  # EB-Habitat: the last env step's subgoal_reward
        result["subgoal_reward"] = float(subgoal[-1])
    return result


def write_episode_result(
    results_dir: str | Path, episode_index: int, step_infos: Sequence[dict[str, Any]], **kwargs: Any
) -> Path:
    """Write ``episode_{episode_index + 1}_final_res.json`` under ``results_dir``; returns its path.

    Args:
        results_dir: the folder (one per subset, as in EmbodiedBench: ``.../<eval_set>/results``).
        episode_index: the 0-based dataset index of the episode (``env.current_episode_index``).
        step_infos: the episode's step infos, as for ``episode_result``.
        **kwargs: ``episode_result``'s keyword arguments.
    """
    path = Path(results_dir) / f"episode_{episode_index + 1}_final_res.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(episode_result(step_infos, **kwargs), ensure_ascii=False), encoding="utf-8")
    return path


def summarize_results(results_dir: str | Path) -> dict[str, float]:
    """Average every numeric key over a subset's ``episode_*_final_res.json`` and write ``summary.json``.

    Returns ``success_rate`` (mean ``task_success``), ``num_episodes`` and the mean of each numeric key, as
    EmbodiedBench's ``average_json_values(selected_key=None)`` does.
    """
    files = sorted(Path(results_dir).glob("episode_*_final_res.json"))
    if not files:
        raise FileNotFoundError(f"no episode_*_final_res.json under {results_dir}")
    results = [json.loads(f.read_text(encoding="utf-8")) for f in files]
    keys = [k for k, v in results[0].items() if isinstance(v, (int, float)) and not isinstance(v, bool)]
    summary: dict[str, float] = {k: sum(float(r[k]) for r in results) / len(results) for k in keys}
    summary["success_rate"] = summary["task_success"]
    summary["num_episodes"] = len(results)
    (Path(results_dir) / SUMMARY_FILE).write_text(json.dumps(summary, indent=2), encoding="utf-8")
    return summary
