"""How much signal is in one REINFORCE gradient of μ? Independent batches of complete training episodes, with
the head held fixed, each give one estimate of the policy gradient; this compares them.

    python benchmarks/reinforce_snr.py --run runs/seed0            # a trained run's μ_hindsight (the RL start)
    python benchmarks/reinforce_snr.py --run runs/seed0 --head scratch    # a fresh μ, as online.init=scratch

For each baseline (``mean``; ``loo``, with 4 rollouts of every episode on 20 envs) and batch size, it collects
``--batches`` batches with torchrl's ``Collector`` as the online stage does, takes the gradient of
``MemoryReinforceLoss``'s actor term on each (the default's gamma and advantage normalisation), and prints:

- ``cos``: the mean cosine similarity between two batches' gradients (1: every batch points the same way; about 0:
  each batch's direction is mostly noise);
- ``snr``: ‖E g‖ / √(tr Var g), the signal over one batch's noise, both estimated without bias from the
  batches (0 when the noise explains all of the spread). For one batch, cos ≈ snr² / (1 + snr²).

The headline (last line) is ``reinforce_gradient_cos_b128_mean: VALUE``, the default's setting.
"""

from __future__ import annotations

import argparse
import itertools
import math
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from collectors.online import make_online_collector, shutdown_collector
from losses.reinforce import MemoryReinforceLoss
from memctrl.factories import make_backbone, make_memory_env
from memctrl.heads import MemoryHead, make_memory_actor

CONFIG_DIR = str(Path(__file__).resolve().parents[1] / "configs")
ROLLOUTS = {  # per baseline: rollouts of each episode, and the envs they run on
    "mean": {"group_size": 1, "num_envs": None},
    "loo": {"group_size": 4, "num_envs": 20},
}


def batch_gradients(
    cfg, backbone, head: MemoryHead, baseline: str, episodes: int, batches: int
) -> torch.Tensor:
    """``(batches, P)``: the actor loss's gradient over μ's parameters on each of ``batches`` fresh batches."""
    setting = ROLLOUTS[baseline]
    env_cfg = OmegaConf.merge(cfg, {"env": {"num_envs": setting["num_envs"] or cfg.env.num_envs}})
    env = make_memory_env(env_cfg, backbone=backbone, eval_set=list(cfg.subsets), split="train",
                          text_observation=False, seed=cfg.seed, group_size=setting["group_size"])  # fmt: skip
    actor = make_memory_actor(head)
    loss_module = MemoryReinforceLoss(actor, gamma=cfg.online.gamma, baseline=baseline,
                                      normalize_advantage=cfg.online.normalize_advantage)  # fmt: skip
    collector = make_online_collector(env, actor, episodes_per_batch=episodes, seed=cfg.seed)
    params = [p for p in head.parameters() if p.requires_grad]
    grads = []
    try:
        for batch in itertools.islice(collector, batches):
            loss = loss_module(batch)["loss_actor"]
            grads.append(torch.cat([g.reshape(-1) for g in torch.autograd.grad(loss, params)]))
    finally:
        shutdown_collector(collector)
    return torch.stack(grads)


def agreement(grads: torch.Tensor) -> tuple[float, float]:
    """Of ``(n, P)`` gradients g_i: the mean pairwise cosine, and ‖E g‖ / √(tr Var g), the signal over one batch's
    noise. ‖ḡ‖² overstates ‖E g‖² by tr Var / n, so that is subtracted (pure noise then reads about 0)."""
    unit = torch.nn.functional.normalize(grads, dim=1)
    cos = unit @ unit.T
    n = len(grads)
    mean_cos = (cos.sum() - cos.diagonal().sum()) / (n * (n - 1))
    centre = grads.mean(dim=0)
    variance = (grads - centre).pow(2).sum() / (n - 1)  # tr Var g, unbiased
    signal = (centre.pow(2).sum() - variance / n).clamp_min(0.0)  # ‖E g‖², unbiased before the clamp
    return float(mean_cos), float((signal / variance).sqrt())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, required=True, help="a trained run's output_dir")
    parser.add_argument(
        "--head",
        default="head_hindsight",
        help="the head under heads/ to hold fixed, or scratch (a fresh μ)",
    )
    parser.add_argument("--batches", type=int, default=8, help="independent batches per setting (>= 2)")
    parser.add_argument("--episodes", type=int, nargs="+", default=[32, 128], help="episodes per batch")
    parser.add_argument("overrides", nargs="*", help="Hydra overrides of the default config")
    args = parser.parse_args()
    if args.batches < 2:
        parser.error("--batches must be at least 2 (the figures compare batches)")
    if 128 not in args.episodes:
        parser.error("--episodes must include 128 (the headline is the default's 128-episode batch)")
    head_dir = args.run / "heads" / args.head
    if args.head != "scratch" and not head_dir.is_dir():
        parser.error(f"no head at {head_dir}: train one with `python -m memctrl.train output_dir={args.run}`")
    torch.set_num_threads(1)
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        cfg = compose(config_name="default", overrides=args.overrides)
    backbone = make_backbone(cfg.backbone)
    torch.manual_seed(cfg.seed)
    if args.head == "scratch":  # as online.init=scratch builds it
        head = MemoryHead(backbone.embedding_dim, hidden_dim=cfg.offline.hidden_dim)
    else:
        head = MemoryHead.from_pretrained(head_dir)
        head.check_backbone(backbone.embedding_dim)
    print(f"head {args.head if args.head == 'scratch' else head_dir}, {args.batches} batches per setting, gamma {cfg.online.gamma}, "
          f"normalize_advantage {cfg.online.normalize_advantage}")  # fmt: skip
    print(f"{'baseline':>8} {'episodes':>8} {'cos':>7} {'snr':>7}")
    headline = math.nan
    for baseline in ROLLOUTS:
        for episodes in args.episodes:
            cos, snr = agreement(batch_gradients(cfg, backbone, head, baseline, episodes, args.batches))
            print(f"{baseline:>8} {episodes:>8} {cos:>7.3f} {snr:>7.3f}")
            if baseline == "mean" and episodes == 128:
                headline = cos
    print(f"reinforce_gradient_cos_b128_mean: {headline:.3f}")


if __name__ == "__main__":
    main()
