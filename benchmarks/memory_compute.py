"""What memory costs in compute: prompt tokens per agent step and seconds per agent step, per method and horizon.

Plays a finished run's methods (its heads, its config) on the first ``--episodes`` eval episodes of every subset
through ``memctrl.evaluation.evaluate_gate``, at the evaluation batch size (``eval.num_envs``), with an HF backbone
(the run's ``backbone.model``, e.g. the trained BabyAI-EB agent). Every ``act_and_embed`` call is timed, and
HFBackbone counts the prompt tokens it prefilled (``HFBackbone.prompt_tokens``). A step is one episode's agent call:
``s/step`` is a call's wall time divided by the episodes it served.

    python benchmarks/memory_compute.py --run runs/agent [--episodes 10] [--horizons 8 unlimited]

Prints one row per method and horizon, then ``tokens_per_step_complete_over_<head>_h8: RATIO`` for the head
that keeps least, the headline, last.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import torch
from omegaconf import OmegaConf

from memctrl.evaluation import control_keep_rate, evaluate_gate
from memctrl.factories import make_backbone, make_method_gate
from memctrl.methods import METHODS


class MeteredBackbone:
    """Delegates to a backbone, timing ``act_and_embed`` and counting the episodes it served."""

    def __init__(self, backbone: Any) -> None:
        self.backbone, self.seconds, self.rows = backbone, 0.0, 0

    def act_and_embed(self, observations, *args):
        start = time.perf_counter()
        out = self.backbone.act_and_embed(observations, *args)
        self.seconds += time.perf_counter() - start
        self.rows += len(observations)
        return out

    def __getattr__(self, name: str) -> Any:
        return getattr(self.backbone, name)


def measure(cfg: Any, backbone: Any, method: str, results: dict, episodes: int) -> dict[str, float]:
    spec = METHODS[method]
    keep_rate = control_keep_rate(method, results["methods"])
    gate = make_method_gate(cfg, method, embedding_dim=backbone.embedding_dim, keep_rate=keep_rate)
    metered = MeteredBackbone(backbone)
    tokens = backbone.prompt_tokens
    records = evaluate_gate(cfg, gate, metered, subsets=list(cfg.subsets), num_episodes=episodes,
                            ask_agent_keep=spec.ask_agent_keep)  # fmt: skip
    return {
        "tokens_per_step": (backbone.prompt_tokens - tokens) / max(1, metered.rows),
        "seconds_per_step": metered.seconds / max(1, metered.rows),
        "kept": sum(r.kept_fraction for r in records) / len(records),
        "success": sum(r.success for r in records) / len(records),
    }


def main(argv: list[str] | None = None) -> dict[str, dict[str, dict[str, float]]]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", type=Path, required=True, help="a finished run directory (config.yaml, heads/)")
    parser.add_argument("--episodes", type=int, default=10, help="eval episodes per subset")
    parser.add_argument("--horizons", nargs="+", default=["8", "unlimited"], help="entries, or 'unlimited'")
    parser.add_argument("--methods", nargs="+", default=None, help="default: the run's eval.methods")
    args = parser.parse_args(argv)
    cfg = OmegaConf.load(args.run / "config.yaml")
    if cfg.backbone.kind != "hf":
        raise SystemExit(f"{args.run} ran backbone={cfg.backbone.kind}; prompt tokens are an HF backbone's")
    cfg.progress = False
    torch.set_num_threads(cfg.torch_threads or torch.get_num_threads())
    results = json.loads((args.run / "results.json").read_text())
    backbone = make_backbone(cfg.backbone)
    methods = args.methods or [m for m in cfg.eval.methods if METHODS[m].gate != "simple"]
    table: dict[str, dict[str, dict[str, float]]] = {}
    print(f"{'method':18s} {'h':>9s} {'tokens/step':>12s} {'s/step':>8s} {'kept %':>7s} {'success %':>9s}")
    for horizon in args.horizons:
        swept = OmegaConf.merge(cfg, {"memory": {"horizon": None if horizon == "unlimited" else int(horizon)}})
        for method in methods:
            row = measure(swept, backbone, method, results, args.episodes)
            table.setdefault(method, {})[horizon] = row
            print(f"{method:18s} {horizon:>9s} {row['tokens_per_step']:12.0f} {row['seconds_per_step']:8.3f} "
                  f"{100 * row['kept']:7.1f} {100 * row['success']:9.1f}")  # fmt: skip
    heads = [m for m in methods if METHODS[m].kind == "head" and "8" in table.get(m, {})]
    if "complete" in table and heads and "8" in table["complete"]:
        lean = min(heads, key=lambda m: table[m]["8"]["kept"])
        ratio = table["complete"]["8"]["tokens_per_step"] / table[lean]["8"]["tokens_per_step"]
        print(f"tokens_per_step_complete_over_{lean}_h8: {ratio:.2f}")
    return table


if __name__ == "__main__":
    main()
