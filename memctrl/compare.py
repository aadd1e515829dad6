"""Pool the results of several runs of one recipe that differ only in their training seed.

    for s in 0 1 2; do python -m memctrl.train seed=$s output_dir=runs/seed$s; done
    python -m memctrl.compare runs/seed0 runs/seed1 runs/seed2 [--out runs/seeds.md]

One run's intervals say how much its 250 eval episodes could have gone otherwise; they do not say how much a new
training seed moves a head (the RL stage in particular). This prints, as markdown:

- per method, its average success in each run, the mean over the runs, and the mean kept %;
- per head, its success minus each of its rivals' (``memctrl.metrics.paired_comparisons``), averaged per episode
  over the runs, with a 95% interval over the episodes (``pooled_paired_difference``). Every run plays the same
  eval episodes, so the episode is the unit they share.

Runs must agree on everything that shapes the table but the seed (the split, the subsets, the episode count, the
gates' settings, the training recipe); the check names any key that differs.

Two more comparisons, pooled the same way:

    python -m memctrl.compare runs/seed0 runs/seed1 runs/seed2 --pair head_rl:head_hindsight   # two methods
    python -m memctrl.compare runs/b0 runs/b1 runs/b2 --against runs/a0 runs/a1 runs/a2          # two recipes

``--pair A:B`` adds A's success minus B's in the same runs. ``--against`` pairs run i with ``--against``'s run i
(each pair one seed, the same episodes; the recipes may differ) and adds, per method both evaluated, this
recipe's success minus the other's.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from memctrl.checkpoint import atomic_write_text
from memctrl.errors import MemCtrlError
from memctrl.methods import METHODS
from memctrl.metrics import paired_comparisons, pooled_paired_difference
from memctrl.report import paired_table, signed_difference
from memctrl.rundir import flatten, is_under

# Config keys that fix which episodes a run played: two recipes compared with --against must agree on them.
EPISODE_KEYS = ("seed", "subsets", "eval.split", "eval.episodes", "env.kind", "env.seed")

# Config keys that may differ between runs being pooled: the seed itself, where the run wrote, how it ran, and
# the horizon sweep (extra columns and the methods in them, not the main table).
FREE_KEYS = {"seed", "output_dir", "stage", "restart_stage", "progress", "torch_threads", "collector", "logger",
             "viz", "eval.horizons", "eval.sweep_methods", "checkpoint", "hydra"}  # fmt: skip


class CompareError(MemCtrlError, ValueError):
    """Runs that cannot be pooled or compared as asked; the message says why and what would do."""


class MissingRunError(MemCtrlError, FileNotFoundError):
    """A run directory without its ``results.json``."""


def load_runs(paths: list[Path]) -> list[dict[str, Any]]:
    """Each run's ``results.json`` (a run directory or the file itself), checked to name only methods of
    ``memctrl.methods.METHODS`` and to differ only in free keys."""
    if len(paths) < 2:
        raise CompareError(f"compare needs at least 2 runs, got {len(paths)}")
    runs = []
    for path in paths:
        file = path / "results.json" if path.is_dir() else path
        if not file.is_file():
            raise MissingRunError(
                f"no results.json at {file}: run `python -m memctrl.train output_dir={path}` first"
            )
        try:
            run = json.loads(file.read_text())
        except json.JSONDecodeError as err:
            raise CompareError(f"{file} is not valid JSON ({err}): rerun the run that wrote it") from err
        if unknown := sorted(set(run.get("methods", {})) - set(METHODS)):
            raise CompareError(
                f"{file} has results for unknown methods {unknown}; valid methods: {list(METHODS)} (a run made "
                f"before the method rename names head_paper 'head_offline': rename its keys to compare it)"
            )
        runs.append(run)
    first = flatten(runs[0].get("config", {}))
    first_agent = runs[0].get("provenance", {}).get("backbone_digest")
    for path, run in zip(paths[1:], runs[1:], strict=True):
        config = flatten(run.get("config", {}))
        differ = sorted(
            k for k in first.keys() | config.keys() if not _free(k) and first.get(k) != config.get(k)
        )
        # A local agent is compared by content where both runs recorded it: one checkpoint at two paths pools,
        # different weights at one path do not.
        agent = run.get("provenance", {}).get("backbone_digest")
        if first_agent and agent:
            differ = [k for k in differ if k != "backbone.model"]
            if agent != first_agent:
                differ.append("backbone (content)")
        elif first_agent or agent:  # one run predates the record: its agent's content is unknown
            differ.append("backbone (content recorded by one run only)")
        if differ:
            raise CompareError(
                f"{path} differs from {paths[0]} in more than the seed: {', '.join(differ)} "
                f"(pool only runs of one recipe; free keys: {', '.join(sorted(FREE_KEYS))})"
            )
    return runs


def compare_runs(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """``{"methods": {NAME: {"success": [per run], "mean": float, "kept_fraction": float}}, "paired": {HEAD:
    {RIVAL: {"diff", "ci95", "episodes"}}}}`` over the methods every run evaluated."""
    methods = [m for m in runs[0]["methods"] if all(m in run["methods"] for run in runs)]
    table = {}
    for m in methods:
        success = [run["methods"][m]["success"]["avg"] for run in runs]
        kept = [run["methods"][m]["kept_fraction"] for run in runs]
        table[m] = {
            "success": success,
            "mean": sum(success) / len(runs),
            "kept_fraction": sum(kept) / len(runs),
        }
    return {"methods": table, "paired": paired_comparisons(*(run["methods"] for run in runs))}


def method_pairs(runs: list[dict[str, Any]], pairs: list[tuple[str, str]]) -> dict[str, dict]:
    """``{"A - B": pooled difference}`` for each ``(A, B)``: method A's success minus method B's in the same runs."""
    out = {}
    for a, b in pairs:
        missing = sorted({m for m in (a, b) for run in runs if "outcomes" not in run["methods"].get(m, {})})
        if missing:
            raise CompareError(f"--pair {a}:{b}: {', '.join(missing)} has no per-episode outcomes in every run; "
                             f"methods there: {sorted(runs[0]['methods'])}")  # fmt: skip
        out[f"{a} − {b}"] = pooled_paired_difference(
            [(run["methods"][a]["outcomes"], run["methods"][b]["outcomes"]) for run in runs]
        )
    return out


def recipe_pairs(runs: list[dict[str, Any]], others: list[dict[str, Any]]) -> dict[str, dict]:
    """Per method both recipes evaluated: this recipe's success minus the other's, run i paired with run i."""
    if len(runs) != len(others):
        raise CompareError(f"--against needs as many runs as it is compared with: {len(others)} against {len(runs)}")
    for i, (run, other) in enumerate(zip(runs, others, strict=True)):
        mine, theirs = flatten(run.get("config", {})), flatten(other.get("config", {}))
        if mine.get("seed") != theirs.get("seed"):
            raise CompareError(f"run {i} has seed {mine.get('seed')} but its --against run seed {theirs.get('seed')}: "
                             f"pair runs of one seed, in the same order")  # fmt: skip
        if differ := [k for k in EPISODE_KEYS if mine.get(k) != theirs.get(k)]:
            named = ", ".join(f"{k}: {mine.get(k)!r} vs {theirs.get(k)!r}" for k in differ)
            raise CompareError(f"run {i} and its --against run played different episodes ({named}): compare runs of "
                             f"one split, subsets and episode count")  # fmt: skip
    methods = [m for m in runs[0]["methods"] if all("outcomes" in r["methods"].get(m, {}) for r in runs + others)]
    return {m: pooled_paired_difference([(r["methods"][m]["outcomes"], o["methods"][m]["outcomes"])
                                         for r, o in zip(runs, others, strict=True)]) for m in methods}  # fmt: skip


def differences_markdown(title: str, differences: dict[str, dict]) -> str:
    lines = ["", title, "", "| Difference | Points (95% CI) |", "|---|---|"]
    lines += [f"| {name} | {signed_difference(d)} |" for name, d in differences.items()]
    return "\n".join(lines)


def comparison_markdown(comparison: dict[str, Any], names: list[str]) -> str:
    """The two tables of ``compare_runs`` as markdown; ``names`` label the runs' columns."""
    lines = ["| Method | " + " | ".join(names) + " | Mean | Kept % (mean) |", "|" + "---|" * (len(names) + 3)]
    for method, row in comparison["methods"].items():
        cells = [f"{100 * s:.1f}" for s in row["success"]]
        lines.append(f"| {method} | " + " | ".join(cells) + f" | {100 * row['mean']:.1f} | "
                     f"{100 * row['kept_fraction']:.1f} |")  # fmt: skip
    if comparison["paired"]:
        lines += ["", f"Success minus each rival's, per episode averaged over the {len(names)} runs (points, 95% CI):",
                  "", paired_table(comparison["paired"])]  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run directories (or their results.json)")
    parser.add_argument("--out", type=Path, default=None, help="also write the markdown here")
    parser.add_argument("--pair", action="append", default=[], metavar="A:B",
                        help="also method A's success minus method B's in the same runs (repeatable)")  # fmt: skip
    parser.add_argument("--against", nargs="+", type=Path, default=None, metavar="RUN",
                        help="runs of another recipe, one per run above and in the same seed order")  # fmt: skip
    args = parser.parse_args(argv)
    try:
        text = _report(args, parser)
    except MemCtrlError as err:  # runs that cannot be compared as asked: one line, exit 2, no traceback
        parser.exit(2, f"error: {err}\n")
    print(text)
    if args.out is not None:
        atomic_write_text(args.out, text + "\n")


def _report(args: argparse.Namespace, parser: argparse.ArgumentParser) -> str:
    pairs = []
    for pair in args.pair:
        a, sep, b = pair.partition(":")
        if not sep or a not in METHODS or b not in METHODS:
            parser.error(f"--pair {pair!r}: expected A:B with two methods of {list(METHODS)}")
        pairs.append((a, b))
    runs = load_runs(args.runs)
    comparison = compare_runs(runs)
    text = comparison_markdown(
        comparison, [path.name if path.is_dir() else path.parent.name for path in args.runs]
    )
    if pairs:
        text += "\n" + differences_markdown("Method against method, per episode averaged over the runs:",
                                            method_pairs(runs, pairs))  # fmt: skip
    if args.against:
        others = load_runs(args.against)
        text += "\n" + differences_markdown(
            f"This recipe minus the --against runs' ({', '.join(str(p) for p in args.against)}), per method:",
            recipe_pairs(runs, others),
        )
    return text


def _free(key: str) -> bool:
    return any(is_under(key, free) for free in FREE_KEYS)


if __name__ == "__main__":
    main()
