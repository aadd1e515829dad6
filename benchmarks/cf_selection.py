"""How the counterfactual recipe's fit settings were chosen: refit round 0 with each setting, score each on val.

Reads a finished counterfactual run (``python -m memctrl.train --config-name counterfactual output_dir=D``): its
round-0 branched episodes (``D/counterfactual/round_0``) and its config. Each row refits a head on those episodes
as the stage does (``memctrl.policy_iteration.fit_head``, seeded as round 0 is) with one setting changed, then
plays it on the val split (``--episodes`` per subset, deterministic head, ``evaluate_round``). Reference rows play
complete memory, the random gate at ``--random-rate``, ``rule`` and the run's μ_hindsight on the same val episodes.
The run's own setting comes first, and its refit must equal the run's round-0 head exactly, or the script stops;
it also stops on a run whose counterfactual stage is unfinished or whose recorded files have changed.

    python benchmarks/cf_selection.py --run runs/cf [--episodes 50]

Every row is ``--fit-seeds`` fits (the mean of their val successes), each scored on ``5 × --episodes`` val
episodes; at 250 episodes one fit's standard error is about 3 points. The eval split is not played. Last line: ``cf_selection_best: SETTING``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from memctrl.errors import ConfigError
from memctrl.factories import make_backbone, make_method_gate
from memctrl.gates import make_gate
from memctrl.heads import MemoryHead
from memctrl.policy_iteration import evaluate_round, fit_head, load_rounds, round_dir, val_rates
from memctrl.rundir import ArtifactError, RunState

# (label, counterfactual overrides, the share of each subset's episodes fitted on)
SETTINGS = (
    ("weighting=priority, zero_weight=0", {"weighting": "priority", "zero_weight": 0.0}, 1.0),
    ("weighting=loss, zero_weight=0", {"weighting": "loss", "zero_weight": 0.0}, 1.0),
    ("weighting=priority, zero_weight=0.1", {"weighting": "priority", "zero_weight": 0.1}, 1.0),
    ("weighting=priority, zero_weight=0.3", {"weighting": "priority", "zero_weight": 0.3}, 1.0),
    ("weighting=priority, zero_weight=1.0", {"weighting": "priority", "zero_weight": 1.0}, 1.0),
    ("weighting=loss, zero_weight=0.03", {"weighting": "loss", "zero_weight": 0.03}, 1.0),
    ("weighting=priority, half the episodes", {"weighting": "priority", "zero_weight": 0.0}, 0.5),
    ("weighting=loss, half the episodes", {"weighting": "loss", "zero_weight": 0.0}, 0.5),
)


def first_share(data, share: float, per_subset: int):
    """The samples of the first ``share`` of each subset's episodes (episode ids run ``subset * per_subset + j``)."""
    keep = (data["episode_id"].reshape(-1) % per_subset) < round(share * per_subset)
    return data[keep]


def references(cfg: DictConfig, backbone, episodes: int, random_rate: float) -> list[tuple[str, float, float]]:
    gates = [("complete", make_gate("complete")), (f"random at {random_rate}", make_gate("random", keep_rate=random_rate,
             seed=cfg.seed)), ("rule", make_gate("rule")),
             ("head_hindsight (the run's)", make_method_gate(cfg, "head_hindsight", embedding_dim=backbone.embedding_dim))]  # fmt: skip
    rows = []
    for label, gate in gates:
        rates = val_rates(cfg, gate, backbone, episodes=episodes)
        rows.append((label, rates["val_success"], rates["val_keep_rate"]))
    return rows


def main(argv: list[str] | None = None) -> tuple[list[tuple[str, float, float]], bool]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", type=Path, required=True, help="a finished counterfactual run directory")
    parser.add_argument("--episodes", type=int, default=50, help="val episodes per subset")
    parser.add_argument("--random-rate", type=float, default=0.35, help="the random reference gate's keep rate")
    parser.add_argument("--fit-seeds", type=int, default=1, help="fits per setting (their mean is printed)")
    parser.add_argument("--settings", type=int, nargs="+", default=None, help="rows of SETTINGS to fit (default all)")
    args = parser.parse_args(argv)
    state = RunState(args.run)
    if not state.is_done("counterfactual"):
        raise SystemExit(f"{args.run}: no finished counterfactual stage in its state.json; finish the run first")
    try:  # the round-0 episodes and the heads read below are the files the run recorded
        for stage in ("offline", "counterfactual"):
            state.verify(stage)
    except ArtifactError as err:
        raise SystemExit(str(err)) from err
    cfg = OmegaConf.load(args.run / "config.yaml")
    cfg.progress, cfg.output_dir = False, str(args.run)
    cfg.eval.split = "val"
    torch.set_num_threads(cfg.torch_threads or torch.get_num_threads())
    backbone = make_backbone(cfg.backbone)
    data = load_rounds([round_dir(args.run, 0)])
    per_subset = cfg.counterfactual.episodes_per_subset
    print(f"{args.run}: round 0 holds {len(data)} decisions from {len(cfg.subsets)} x {per_subset} train episodes; "
          f"each row scored on {len(cfg.subsets)} x {args.episodes} val episodes")  # fmt: skip
    recipe = {"weighting": cfg.counterfactual.weighting, "zero_weight": float(cfg.counterfactual.zero_weight)}
    own = (f"the run's: weighting={recipe['weighting']}, zero_weight={recipe['zero_weight']:g}", recipe, 1.0)
    chosen = [SETTINGS[i] for i in args.settings] if args.settings is not None else list(SETTINGS)
    rows, same = [], False
    for label, overrides, share in [own, *(row for row in chosen if row[1:] != own[1:])]:
        start = time.perf_counter()
        fitted = OmegaConf.merge(cfg, {"counterfactual": overrides | {"round_eval_episodes": args.episodes}})
        fits = []
        try:
            for k in range(args.fit_seeds):  # fit seed k: the head's init and the batches; k = 0 is round 0's
                seeded = OmegaConf.merge(fitted, {"seed": cfg.seed + k})
                torch.manual_seed(seeded.seed * 1_000_003)  # as round 0's fit is seeded
                head = fit_head(seeded, first_share(data, share, per_subset), backbone.embedding_dim)
                fits.append((head, evaluate_round(fitted, backbone, head)))  # the same val episodes for every k
        except ConfigError as err:  # e.g. every Δ of the share is 0 and Δ = 0 weighs nothing
            print(f"  {label:40s} not fitted: {err}")
            continue
        head = fits[0][0]
        rows.append((label, sum(f[1]["val_success"] for f in fits) / len(fits),
                     sum(f[1]["val_keep_rate"] for f in fits) / len(fits)))  # fmt: skip
        each = ", ".join(f"{100 * f[1]['val_success']:.1f}" for f in fits)
        print(f"  {label:40s} val success {100 * rows[-1][1]:5.1f}%  kept {100 * rows[-1][2]:5.1f}%  "
              f"({each}; {time.perf_counter() - start:.0f} s)", flush=True)  # fmt: skip
        if overrides is recipe:  # the run's own setting must refit the run's round-0 head exactly
            saved = MemoryHead.from_pretrained(round_dir(args.run, 0) / "head").state_dict()
            same = all(torch.equal(saved[k], v) for k, v in head.state_dict().items())
            print(f"  (refit with the run's setting: the same head as its round 0: {same})")
            if not same:
                raise SystemExit(
                    f"refitting {args.run}'s round 0 with its own setting did not reproduce its head: this code or "
                    f"machine fits differently from the run's, so the rows would not rank settings for that run"
                )
    print("references on the same val episodes:")
    for label, success, kept in references(cfg, backbone, args.episodes, args.random_rate):
        print(f"  {label:40s} val success {100 * success:5.1f}%  kept {100 * kept:5.1f}%")
    best = max(rows, key=lambda row: row[1])
    print(f"cf_selection_best: {best[0]}")
    return rows, same


if __name__ == "__main__":
    main()
