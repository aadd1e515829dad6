"""The paper's metrics, per subset and averaged.

Per episode: success (``task_success`` at the end), steps taken, observations kept, invalid actions. Per method:
success rate per subset with a 95% Wilson interval, the average over subsets (its interval pools the episodes),
the fraction of steps kept (averaged over episodes), memory efficiency E = 1 − kept/steps, invalid actions per
episode, and the weighted score W = success · (1 − kept%/100) (the paper's W with one benchmark).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass


@dataclass(frozen=True)
class EpisodeRecord:
    """What one evaluated episode contributes to the metrics."""

    subset: str
    episode_index: int
    success: bool
    steps: int
    kept: int
    invalid: int

    @property
    def kept_fraction(self) -> float:
        return self.kept / max(1, self.steps)


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """The 95% Wilson score interval of a binomial proportion (sound at 0% and 100%, unlike the normal one)."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def summarize(records: Sequence[EpisodeRecord], subsets: Sequence[str]) -> dict:
    """The ``results.json`` entry of one method: success (+ CI) per subset and ``avg``, kept fraction,
    memory efficiency, invalid actions per episode, weighted score and the episode count."""
    missing = [s for s in subsets if not any(r.subset == s for r in records)]
    if missing:
        raise ValueError(
            f"no evaluated episodes for subsets {missing}; evaluated: {sorted({r.subset for r in records})}"
        )
    success, interval = {}, {}
    for subset in subsets:
        rows = [r for r in records if r.subset == subset]
        wins = sum(r.success for r in rows)
        success[subset] = wins / len(rows)
        interval[subset] = list(wilson_interval(wins, len(rows)))
    chosen = [r for r in records if r.subset in subsets]
    success["avg"] = sum(success[s] for s in subsets) / len(subsets)
    interval["avg"] = list(wilson_interval(sum(r.success for r in chosen), len(chosen)))
    kept = sum(r.kept_fraction for r in chosen) / len(chosen)
    return {
        "success": success,
        "success_ci95": interval,
        "kept_fraction": kept,
        "memory_efficiency": 1.0 - kept,
        "invalid_actions": sum(r.invalid for r in chosen) / len(chosen),
        "steps": sum(r.steps for r in chosen) / len(chosen),
        "weighted_score": success["avg"] * (1.0 - kept),
        "episodes": len(chosen),
    }
