"""``results.json``, ``results.md`` (laid out like the paper's Table 1) and the horizon-sweep table and plot."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from memctrl.checkpoint import atomic_write_text

SHORT = {"base": "Base", "common_sense": "Common", "complex_instruction": "Complex", "spatial": "Spatial",
         "long_horizon": "Long", "visual_appearance": "Visual"}  # fmt: skip
# What the heads were trained on, by results.json's "protocol" (``training_protocol``).
PROTOCOLS = {
    "held_out": "the heads trained on train episodes that no eval subset holds",
    "paper": "the heads trained on the eval episodes they are scored on (env.train_on_eval=true, as in the paper): "
    "not a held-out estimate",
}


def training_protocol(env: Any) -> str:
    """``"paper"`` when an EmbodiedBench run's heads trained on the eval episodes (``env.train_on_eval``), else
    ``"held_out"`` (BabyAI-EB always trains on its own train split)."""
    return "paper" if env["kind"] != "babyai_eb" and env["train_on_eval"] else "held_out"


def results_table(methods: dict[str, dict], subsets: Sequence[str]) -> str:
    """Markdown: success (%) per subset and on average (with its 95% CI), kept %, invalid actions/episode, W."""
    header = ["Method", "Avg", *(SHORT.get(s, s) for s in subsets), "Avg 95% CI", "Kept %", "Invalid/ep", "W"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name, m in methods.items():
        lo, hi = m["success_ci95"]["avg"]
        cells = [name, f"{100 * m['success']['avg']:.1f}", *(f"{100 * m['success'][s]:.0f}" for s in subsets),
                 f"[{100 * lo:.1f}, {100 * hi:.1f}]", f"{100 * m['kept_fraction']:.1f}",
                 f"{m['invalid_actions']:.2f}", f"{100 * m['weighted_score']:.1f}"]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def paired_table(paired: dict[str, dict[str, dict]]) -> str:
    """Markdown: each head's success minus each baseline's on the same episodes (points, with the 95% CI)."""
    rivals = list(dict.fromkeys(rival for comparisons in paired.values() for rival in comparisons))
    lines = ["| Head | " + " | ".join(f"− {r}" for r in rivals) + " |", "|" + "---|" * (len(rivals) + 1)]
    for head, comparisons in paired.items():
        cells = [signed_difference(comparisons[r]) if r in comparisons else "–" for r in rivals]
        lines.append(f"| {head} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def signed_difference(comparison: dict) -> str:
    """A paired difference as points with its 95% interval: ``+2.8 [+0.1, +5.5]``."""
    lo, hi = comparison["ci95"]
    return f"{100 * comparison['diff']:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]"


def sweep_table(sweep: dict[str, dict[str, dict]]) -> str:
    """Markdown: average success (%) of every method at every horizon."""
    horizons = list(sweep)
    methods = list(next(iter(sweep.values())))
    lines = [
        "| Method | " + " | ".join(f"h={h}" for h in horizons) + " |",
        "|" + "---|" * (len(horizons) + 1),
    ]
    for method in methods:
        cells = [f"{100 * sweep[h][method]['success']['avg']:.1f}" for h in horizons]
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_sweep(sweep: dict[str, dict[str, dict]], path: Path) -> Path:
    """Success against horizon, one line per method, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    horizons = list(sweep)
    fig, ax = plt.subplots(figsize=(6, 4))
    for method in next(iter(sweep.values())):
        ax.plot(
            horizons, [100 * sweep[h][method]["success"]["avg"] for h in horizons], marker="o", label=method
        )
    ax.set_xlabel("context horizon h (entries)")
    ax.set_ylabel("average success (%)")
    ax.set_title("Success against horizon (BabyAI-EB eval)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_results(results: dict[str, Any], output_dir: Path, subsets: Sequence[str]) -> None:
    """Write ``results.json`` and ``results.md`` (plus ``sweep.png`` when there is a sweep)."""
    atomic_write_text(output_dir / "results.json", json.dumps(results, indent=2))  # never half a file
    split = results.get("config", {}).get("eval", {}).get("split", "eval")
    protocol = results["protocol"]
    text = ["# MemCtrl results", "", f"Protocol: **{protocol}**, {PROTOCOLS[protocol]}.", "",
            f"Success (%) on the {split} split, kept % of steps, invalid actions per episode,",
            "and W = success · (1 − kept%/100) (%).", "", results_table(results["methods"], subsets)]  # fmt: skip
    if "paired" in results:
        text += ["", "## Paired differences (success points, the same episodes, 95% CI)", "",
                 "Each head's success minus a rival's, episode by episode; `random` is the random gate at that",
                 "head's own keep rate, `random1` the same but always keeping the first step, `rule` the hand-written",
                 "keep rule. An interval above 0 is a significant win even where the two intervals above overlap.", "", paired_table(results["paired"])]  # fmt: skip
    if "sweep" in results:
        text += ["", "## Horizon sweep (average success, %)", "", sweep_table(results["sweep"])]
        plot_sweep(results["sweep"], output_dir / "sweep.png")
    atomic_write_text(output_dir / "results.md", "\n".join(text) + "\n")
