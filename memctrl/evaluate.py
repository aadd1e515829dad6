"""Evaluate gates (none, complete, simple, μ heads, random, novelty) on BabyAI-EB's (or EmbodiedBench's) subsets.

``python -m memctrl.evaluate output_dir=runs/x`` evaluates the heads saved under ``runs/x/heads`` and every
baseline, and writes ``runs/x/evaluate/results.{json,md}`` (the training run's own ``results.json`` is left as it
is); ``'eval.methods=[none,head_rl]'`` or ``memory.horizon=8`` narrow or change it, and ``eval.split=val`` plays
BabyAI-EB's held-out validation split instead (into ``runs/x/evaluate_val/``). Methods already evaluated at a
horizon are read back from ``runs/x/eval/``. The same functions serve the ``eval`` stage of ``memctrl.train``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import hydra
import torch
from omegaconf import DictConfig
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm import tqdm

from memctrl.backbones.base import Backbone
from memctrl.envs.memory_env import MemoryControlEnv
from memctrl.experts.results import summarize_results, write_episode_result
from memctrl.metrics import EpisodeRecord


def evaluate_gate(
    cfg: Any,
    gate: TensorDictModuleBase,
    backbone: Backbone,
    *,
    subsets: Sequence[str],
    num_episodes: int,
    ask_agent_keep: bool = False,
    desc: str = "eval",
    results_dir: Path | None = None,
) -> list[EpisodeRecord]:
    """Play the first ``num_episodes`` eval episodes of every subset with ``gate`` deciding b (deterministic).

    The horizon is ``cfg.memory.horizon``. Each episode index is counted once; sub-episodes that wrap past the
    last index are dropped. The backbone is reseeded per subset, so every gate meets the same random numbers.
    With ``results_dir``, every episode is also written in EmbodiedBench's own format,
    ``<results_dir>/<subset>/results/episode_{i}_final_res.json``, with a ``summary.json`` per subset.
    """
    records: list[EpisodeRecord] = []
    for subset in subsets:
        # Every gate meets the same agent randomness on a subset, whichever process plays it.
        backbone.reseed(cfg.seed + list(cfg.subsets).index(subset))
        env = MemoryControlEnv.from_config(
            cfg,
            backbone=backbone,
            eval_set=subset,
            split=cfg.eval.split,
            episodes="sequential",
            ask_agent_keep=ask_agent_keep,
            num_envs=min(cfg.eval.num_envs, num_episodes),
        )
        available = int(env.envs[0].number_of_episodes)
        if num_episodes > available:
            env.close()
            raise ValueError(
                f"eval.episodes={num_episodes} but the {subset!r} {cfg.eval.split} split holds {available} episodes; "
                f"choose eval.episodes in [1, {available}]"
            )
        subset_dir = None if results_dir is None else results_dir / subset / "results"
        records.extend(_play(env, gate, subset, num_episodes, desc=f"{desc}/{subset}", progress=cfg.progress,
                             results_dir=subset_dir))  # fmt: skip
        if subset_dir is not None:
            summarize_results(subset_dir)
        env.close()
    return records


def _play(
    env: MemoryControlEnv,
    gate: TensorDictModuleBase,
    subset: str,
    num_episodes: int,
    *,
    desc: str,
    progress: bool,
    results_dir: Path | None,
) -> list[EpisodeRecord]:
    batch = env.batch_size[0]
    done_episodes: dict[int, EpisodeRecord] = {}
    steps, kept, invalid = [0] * batch, [0] * batch, [0] * batch
    bar = tqdm(total=num_episodes, desc=desc, disable=not progress, leave=False)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.reset()
        while len(done_episodes) < num_episodes:
            td = gate(td)
            td, td_next = env.step_and_maybe_reset(td)
            nxt = td["next"]
            for k in range(batch):
                steps[k] += 1
                kept[k] += int(td["action"][k].item() > 0.5)
                invalid[k] += int(nxt["action_valid"][k].item() < 0.5)
                if nxt["done"][k].item():
                    index = int(td["episode_index"][k].item())
                    if index < num_episodes and index not in done_episodes:
                        done_episodes[index] = EpisodeRecord(
                            subset,
                            index,
                            bool(nxt["task_success"][k].item() > 0.5),
                            steps[k],
                            kept[k],
                            invalid[k],
                        )
                        bar.update(1)
                        if results_dir is not None:
                            write_episode_result(results_dir, index, env.finished_infos[k])
                    steps[k] = kept[k] = invalid[k] = 0
            td = td_next
    bar.close()
    return [done_episodes[i] for i in sorted(done_episodes)]


@hydra.main(config_path="../configs", config_name="default", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from memctrl.train import evaluate_methods, validate_config

    validate_config(cfg)
    split = cfg.eval.split
    evaluate_methods(
        cfg, report_dir=Path(cfg.output_dir) / ("evaluate" if split == "eval" else f"evaluate_{split}")
    )


if __name__ == "__main__":
    main()
