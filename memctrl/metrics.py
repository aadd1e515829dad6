"""The paper's metrics, per subset and averaged.

Per episode: success (``task_success`` at the end), steps taken, observations kept, invalid actions. Per method:
success rate per subset with a 95% Wilson interval, the average over subsets (its interval pools the episodes),
the fraction of steps kept (averaged over episodes), memory efficiency E = 1 − kept/steps, invalid actions per
episode, and the weighted score W = success · (1 − kept%/100) (the paper's W with one benchmark).

Every gate plays the same eval episodes (the same worlds and instructions), so two gates can also be compared
episode by episode: ``paired_difference`` is the mean of the per-episode success differences with its 95%
interval. Two separate intervals that overlap do not mean the difference is not significant; this test
answers that question directly, and it is much tighter because each episode's difficulty cancels.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from memctrl.methods import METHODS, rivals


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
    # Per-episode success in episode order, for paired comparisons between gates on the same episodes.
    ordered = sorted(chosen, key=lambda r: r.episode_index)
    outcomes = {s: [int(r.success) for r in ordered if r.subset == s] for s in subsets}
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
        "outcomes": outcomes,
    }


def paired_difference(a: dict[str, Sequence[int]], b: dict[str, Sequence[int]]) -> dict:
    """Success of gate ``a`` minus gate ``b`` on the same episodes (``summarize``'s ``outcomes``, per subset in
    episode order): the mean per-episode difference over every episode, and its 95% normal interval
    (mean ± 1.96 · sd / √n, n = episodes). With the same number of episodes per subset the mean is the difference
    of the two ``avg`` success rates."""
    return pooled_paired_difference([(a, b)])


def pooled_paired_difference(
    pairs: Sequence[tuple[dict[str, Sequence[int]], dict[str, Sequence[int]]]],
) -> dict:
    """``paired_difference`` over several runs that played the same episodes (runs of one recipe with different
    training seeds), one ``(a, b)`` pair of outcomes per run. Each episode's difference is first averaged over
    the runs, so the interval is over the episodes, the unit the runs share: one hard episode counts once, not
    once per run."""
    per_run = []
    for a, b in pairs:
        if a.keys() != b.keys() or any(len(a[s]) != len(b[s]) for s in a):
            raise ValueError(
                "paired comparison needs the same episodes: got "
                f"{ {s: len(v) for s, v in a.items()} } against { {s: len(v) for s, v in b.items()} } per subset"
            )
        per_run.append([x - y for s in sorted(a) for x, y in zip(a[s], b[s], strict=True)])
    if any(len(d) != len(per_run[0]) for d in per_run):
        raise ValueError(f"runs played different numbers of episodes: {[len(d) for d in per_run]}")
    diffs = [sum(column) / len(column) for column in zip(*per_run, strict=True)]
    n = len(diffs)
    if n < 2:
        raise ValueError(f"paired comparison needs at least 2 episodes, got {n}")
    mean = sum(diffs) / n
    sd = math.sqrt(sum((d - mean) ** 2 for d in diffs) / (n - 1))
    half = 1.959964 * sd / math.sqrt(n)
    return {"diff": mean, "ci95": [mean - half, mean + half], "episodes": n}


def paired_comparisons(*runs: dict[str, dict]) -> dict[str, dict[str, dict]]:
    """Every learned head against its rivals (``memctrl.methods.rivals``) on the same episodes, in one run's
    ``methods``, or pooled over several runs' (``pooled_paired_difference``). A comparison needs both gates' ``outcomes`` in
    every run: summaries evaluated before outcomes were recorded are skipped, and so is a head left with no
    rival."""

    def recorded(method: str) -> bool:
        return all("outcomes" in run.get(method, {}) for run in runs)

    out: dict[str, dict[str, dict]] = {}
    for head in (m for m in runs[0] if m in METHODS and METHODS[m].kind == "head" and recorded(m)):
        comparisons = {
            name: pooled_paired_difference([(run[head]["outcomes"], run[method]["outcomes"]) for run in runs])
            for name, method in rivals(head).items()
            if recorded(method)
        }
        if comparisons:
            out[head] = comparisons
    return out
