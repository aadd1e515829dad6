"""Plots drawn from a run directory, with no command line: training (``memctrl.policy_iteration``) and
``memctrl.visualize`` both call this module.

- ``learning_curves.png``: offline BCE loss and accuracy (``train/head_*``), online return and keep rate
  (``rollout/return``, ``rollout/keep_rate``) from the CSV logs (``logger.backend: csv``); a metric that was not
  logged leaves a note in its panel;
- ``sweep.png``: success against horizon from ``results.json["sweep"]`` (``eval.horizons`` non-empty);
- ``rounds.png``: counterfactual policy iteration per round (:func:`plot_rounds`).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np

from memctrl.report import plot_sweep
from memctrl.rundir import RunDir

DPI = 100  # px per inch: every size below is in pixels
# Learning curves: one 2 x 2 figure of CURVES_SIZE px.
CURVES_SIZE = (1000, 700)  # px (width, height)
CURVE_PANELS = (
    ("offline BCE loss", "step", (("train/head_paper_loss", False), ("train/head_hindsight_loss", False))),
    (
        "offline accuracy",
        "step",
        (("train/head_paper_accuracy", False), ("train/head_hindsight_accuracy", False)),
    ),
    ("online return (per episode)", "iteration", (("rollout/return", True),)),
    ("online keep rate", "iteration", (("rollout/keep_rate", True),)),
)  # (title, x label, ((metric, required), ...)): an optional metric missing is not worth a note
ROUNDS_SIZE = (700, 450)  # px (width, height)
ROUND_SERIES = (("success", "behaviour success (train)"), ("keep_rate", "behaviour keep rate"),
                ("nonzero_delta", "decisions with Δ ≠ 0"), ("val_success", "head success (val)"),
                ("val_keep_rate", "head keep rate (val)"))  # fmt: skip


def plot_run(run: RunDir) -> dict[str, Path]:
    """Write the learning curves and (when the run has one) the sweep plot under ``run.plots``.

    Returns:
        The written PNGs by name: ``learning_curves``, and ``sweep`` with a sweep.
    """
    run.plots.mkdir(parents=True, exist_ok=True)
    results = read_results(run)
    written = {"learning_curves": plot_learning_curves(run.logs, run.plots / "learning_curves.png")}
    if "sweep" in results:
        written["sweep"] = plot_sweep(results["sweep"], run.plots / "sweep.png")
    return written


def read_results(run: RunDir) -> dict[str, Any]:
    """The run's ``results.json``, or ``{}`` before evaluation has written it."""
    return json.loads(run.results.read_text()) if run.results.is_file() else {}


# -- learning curves ---------------------------------------------------------------------------------------------


def read_scalar(logs: Path, name: str) -> tuple[np.ndarray, np.ndarray] | None:
    """Steps and values of metric ``name`` from torchrl's ``CSVLogger`` files, or ``None`` if it was not logged.

    ``CSVLogger(exp_name="memctrl", log_dir=logs)`` writes ``logs/memctrl/scalars/<name>.csv`` with one
    ``step,value`` row per call and no header (``train/x`` becomes ``train/x.csv``). Its files are opened for
    appending, so a run started afresh (or resumed from a checkpoint) in the same directory logs some steps again:
    a row replaces every earlier row at its step or later.

    Args:
        logs: the logger's directory, ``<output_dir>/logs``.
        name: the metric, e.g. ``"train/offline_loss"``.
    """
    path = logs / "memctrl" / "scalars" / f"{name}.csv"
    if not path.is_file():
        return None
    rows: list[tuple[float, float]] = []
    with path.open() as f:
        for step, value in csv.reader(f):
            while rows and rows[-1][0] >= float(step):
                rows.pop()
            rows.append((float(step), float(value)))
    if not rows:
        return None
    steps, values = np.array(rows).T
    return steps, values


def plot_learning_curves(logs: Path, path: Path) -> Path:
    """Offline loss and accuracy, online return and keep rate, one panel each, as a ``CURVES_SIZE`` PNG.

    Args:
        logs: ``<output_dir>/logs`` (the CSV logger's directory).
        path: the PNG to write.
    """
    plt = pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(CURVES_SIZE[0] / DPI, CURVES_SIZE[1] / DPI), dpi=DPI)
    for ax, (title, xlabel, metrics) in zip(axes.flat, CURVE_PANELS, strict=True):
        missing = []
        for name, required in metrics:
            series = read_scalar(logs, name)
            if series is not None:
                ax.plot(*series, marker="." if len(series[0]) < 30 else None, label=name)
            elif required:
                missing.append(name)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel(xlabel, fontsize=8)
        ax.tick_params(labelsize=7)
        if ax.lines:
            ax.legend(fontsize=7)
        if missing:  # centred when the panel is empty, in a corner otherwise
            x, y, ha, va = (0.02, 0.02, "left", "bottom") if ax.lines else (0.5, 0.5, "center", "center")
            if not ax.lines:
                ax.set_xticks([]), ax.set_yticks([])
            note = f"not logged: {', '.join(missing)}\n(looked under {logs / 'memctrl' / 'scalars'})"
            ax.text(x, y, note, transform=ax.transAxes, ha=ha, va=va, fontsize=7, color="0.4", wrap=True)
    fig.suptitle("MemCtrl learning curves", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def plot_rounds(rounds: list[dict[str, Any]], path: Path) -> Path:
    """Counterfactual policy iteration per round: success and keep rate of the behaviour gate's episodes, the
    fraction of decisions with Δ ≠ 0, and (when scored) each round's head on val; one ``ROUNDS_SIZE`` PNG.

    Args:
        rounds: ``memctrl.policy_iteration``'s ``rounds.json`` rows (``round``, ``success``, ``keep_rate``,
            ``nonzero_delta``, optionally ``val_success`` and ``val_keep_rate``).
        path: the PNG to write.
    """
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(ROUNDS_SIZE[0] / DPI, ROUNDS_SIZE[1] / DPI), dpi=DPI)
    x = [row["round"] for row in rounds]
    for key, label in ROUND_SERIES:
        if all(key in row for row in rounds):
            ax.plot(x, [100 * row[key] for row in rounds], marker="o", label=label)
    ax.set_xticks(x)
    ax.set_xlabel("round (0: random behaviour gate)", fontsize=8)
    ax.set_ylabel("%", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.legend(fontsize=7)
    ax.set_title("Counterfactual policy iteration", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
