"""Pipeline overhead: skill steps per second of ``MemoryControlEnv`` through torchrl's ``Collector`` (built by
``make_online_collector``) against the bare BabyAI-EB envs driven by the same planner agent in a plain loop.

The bare loop does the agent's and the env's work exactly as ``MemoryControlEnv`` orders it, without torchrl
or TensorDicts: per env step, every sub-episode's response is decoded (``decode_plan``) and stepped with the
memory rule fed its context, the update rule ``C' = C ∪ {(O_c, a)}`` stores a ``MemoryEntry`` with the
embedding, then one ``PlannerBackbone.act_and_embed`` over the running sub-episodes (the planner's ``act``
plus the encoder's ``embed``), then finished ones are reset (episode drawn from the same seeded generator) and
embedded. With the same seed the two sides therefore play *identical* episodes (checked: the pipeline's
episodes, as (episode index, length), are among the bare loop's), and the bare loop runs exactly as many env
steps as the collector took (``collector._frames``: the yielded episodes plus those still in flight). What the
pipeline adds is the rest: TensorDict outputs and specs, the gate's forward, ``max_similarity``, the reward,
the ``description`` strings, step-and-maybe-reset, and the collector's assembly of complete episodes.

The pipeline is measured as online training runs it: without the ``description`` text unless
``collector.text_observation`` is set (one more line measures the other setting, to show what the text costs).
Measured at the default config's ``env.num_envs`` (20 sub-episodes over the five subsets, what training runs)
and at 1 sub-episode (the worst case: torchrl's per-step cost is paid for one skill step), with the
``complete`` gate (contexts match exactly) and with μ (a ``MemoryHead`` actor, sampled; the bare loop samples
the same head with the same torch seed, so its decisions match too). Each repeat runs bare and pipeline back
to back; figures are medians over repeats. Rates are reported per wall-clock second and per CPU second of this
(single-threaded) process; the headline uses CPU seconds, which other jobs on shared cores move far less than
wall time.

    python benchmarks/pipeline_overhead.py [--repeats 4] [--batches 1] [--profile]

Headline (last line): ``pipeline_overhead_ratio: VALUE``, bare steps per CPU second over pipeline steps per
CPU second at the default ``env.num_envs`` with the ``complete`` gate (target <= 1.3). ``--profile`` adds a
cProfile of the pipeline at both sizes, its time grouped by where it is spent.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import statistics
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig
from tensordict import TensorDictBase

from collectors.online import make_online_collector
from memctrl.envs.memory_env import EMPTY_PLAN, first_action
from memctrl.factories import make_backbone, make_embodied_env, make_memory_env
from memctrl.gates import make_gate
from memctrl.heads import MemoryHead, make_memory_actor
from memctrl.memory import MemoryBank, MemoryEntry, update_memory

CONFIG_DIR = str(Path(__file__).resolve().parents[1] / "configs")
GATES = ("complete", "mu")
# Where profiled time is charged, first match wins (C functions are charged to their caller).
PROFILE_GROUPS = (
    ("minigrid", "BabyAI-EB env (minigrid)"),
    ("memctrl/envs/babyai", "BabyAI-EB env (minigrid)"),
    ("memctrl/backbones", "planner agent (act, embed, decode_plan)"),
    ("memctrl/envs/memory_env", "MemoryControlEnv glue"),
    ("memctrl/memory", "MemoryControlEnv glue"),
    ("memctrl/gates", "gate forward"),
    ("torchrl/collectors", "torchrl collector"),
    ("torchrl/envs", "torchrl EnvBase.step, step_mdp, maybe_reset"),
    ("torchrl/", "torchrl other"),
    ("tensordict/tensorclass", "tensordict non-tensor data (description)"),
    ("tensordict/_lazy", "tensordict non-tensor data (description)"),
    ("tensordict/", "tensordict"),
    ("torch/utils/_pytree", "torch pytree (tensorclass results: description)"),
    ("torch/", "torch (Python side)"),
    ("importlib", "importlib (tensordict from_any's find_spec)"),
)


def load_config() -> DictConfig:
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        return compose(config_name="default")


def make_policy(cfg: DictConfig, gate: str) -> tuple[object, Callable[[torch.Tensor], list[bool]]]:
    """The gate as a collector policy, and the same decision for the bare loop: ``(B, D)`` -> B keep bits."""
    if gate == "complete":
        return make_gate("complete"), lambda embeddings: [True] * embeddings.shape[0]
    head = MemoryHead(cfg.backbone.embedding_dim, hidden_dim=cfg.offline.hidden_dim)

    def keep(embeddings: torch.Tensor) -> list[bool]:
        with torch.no_grad():  # the actor's draw: Bernoulli(logits).sample() on (B, 1)
            return torch.distributions.Bernoulli(logits=head(embeddings)).sample().reshape(-1).bool().tolist()

    return make_memory_actor(head), keep


def bare_loop(
    cfg: DictConfig, num_envs: int, env_steps: int, keep: Callable[[torch.Tensor], list[bool]]
) -> tuple[float, float, list[tuple[int, int]]]:
    """Wall and CPU seconds for ``env_steps`` steps of ``num_envs`` bare envs + the agent, and the completed
    episodes as (episode index, length)."""
    subsets = list(cfg.subsets)
    envs = [
        make_embodied_env(cfg.env, eval_set=subsets[k % len(subsets)], split="train") for k in range(num_envs)
    ]
    backbone = make_backbone(cfg.backbone)
    banks = [MemoryBank(cfg.memory.horizon) for _ in envs]
    rng = np.random.default_rng(cfg.seed)  # MemoryControlEnv's episode order: the same draws
    observations: list[dict] = [{}] * num_envs
    responses = [EMPTY_PLAN] * num_envs
    embeddings = torch.zeros(num_envs, backbone.embedding_dim)  # (B, D)
    episode, length, completed = [0] * num_envs, [0] * num_envs, []

    def agent(ks: list[int]) -> None:
        if not ks:
            return
        with torch.no_grad():
            texts, embedded = backbone.act_and_embed(
                [observations[k] for k in ks], [envs[k].episode_language_instruction for k in ks],
                [banks[k].context() for k in ks], [list(envs[k].language_skill_set) for k in ks],
            )  # fmt: skip
        for row, k in enumerate(ks):
            responses[k], embeddings[k] = texts[row], embedded[row].float()

    def start(ks: list[int]) -> None:
        for k in ks:
            episode[k], length[k] = int(rng.integers(envs[k].number_of_episodes)), 0
            banks[k].clear()
            observations[k] = envs[k].reset(episode_index=episode[k])
        agent(ks)

    start(list(range(num_envs)))  # untimed, as the collector's first reset is (it happens in its constructor)
    wall, cpu = time.perf_counter(), time.process_time()
    for _ in range(env_steps):
        bits = keep(embeddings)
        finished = []
        for k, env in enumerate(envs):
            action = first_action(responses[k], env.language_skill_set)
            context = [entry.observation for entry in banks[k].context()]
            next_observation, _, done, info = env.step(action, reasoning=responses[k], context=context)
            step = int(observations[k].get("env_step", 0))
            entry = MemoryEntry(observations[k], action, info["env_feedback"], step, embeddings[k].clone(),
                                bool(info["last_action_success"]))  # fmt: skip
            update_memory(banks[k], entry, bits[k])
            observations[k] = next_observation
            length[k] += 1
            if done:
                finished.append(k)
                completed.append((episode[k], length[k]))
        agent([k for k in range(num_envs) if k not in finished])
        start(finished)
    return time.perf_counter() - wall, time.process_time() - cpu, completed


def episodes_of(batch: TensorDictBase) -> list[tuple[int, int]]:
    """(episode index, length) of each complete episode in a flat (``traj_format="cat"``) batch."""
    out, first = [], 0
    for last in batch["next", "done"].reshape(-1).nonzero().reshape(-1).tolist():
        out.append((int(batch["episode_index"][first]), last - first + 1))
        first = last + 1
    return out


def pipeline(
    cfg: DictConfig, num_envs: int, policy: object, batches: int, text: bool,
    profile: cProfile.Profile | None = None,
) -> tuple[float, float, float, int, list[tuple[int, int]]]:  # fmt: skip
    """Wall and CPU seconds to collect ``batches`` batches of ``online.episodes_per_batch`` complete episodes,
    the collector's construction (wall seconds, not in the first two), the env frames it took, and the
    episodes yielded."""
    env = make_memory_env(cfg, eval_set=list(cfg.subsets), split="train", num_envs=num_envs,
                          text_observation=text)  # fmt: skip
    played: list[tuple[int, int]] = []
    construction = time.perf_counter()
    collector = make_online_collector(
        env, policy, episodes_per_batch=cfg.online.episodes_per_batch, seed=cfg.seed
    )
    construction = time.perf_counter() - construction
    if profile is not None:
        profile.enable()
    wall, cpu = time.perf_counter(), time.process_time()
    try:
        for i, batch in enumerate(collector):
            played += episodes_of(batch)
            if i + 1 == batches:
                break
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    finally:
        if profile is not None:
            profile.disable()
        collector.shutdown()
    return wall, cpu, construction, collector._frames, played


def compare(
    cfg: DictConfig, num_envs: int, gate: str, batches: int, seed: int, text: bool
) -> dict[str, float]:
    """One repeat: the pipeline, then the bare loop for as many env steps; both from the same seeds."""
    torch.manual_seed(seed)
    policy, keep = make_policy(cfg, gate)
    state = torch.get_rng_state()
    wall, cpu, construction, frames, played = pipeline(cfg, num_envs, policy, batches, text)
    torch.set_rng_state(state)  # μ's draws: the same random numbers in the bare loop
    bare_wall, bare_cpu, completed = bare_loop(cfg, num_envs, frames // num_envs, keep)
    same = not Counter(played) - Counter(completed)
    return {"steps": frames, "same": same, "construction": construction, "wall": frames / wall,
            "cpu": frames / cpu, "bare_wall": frames / bare_wall, "bare_cpu": frames / bare_cpu}  # fmt: skip


def print_profile(cfg: DictConfig, num_envs: int, batches: int, text: bool) -> None:
    """cProfile the pipeline with the complete gate; its time grouped by PROFILE_GROUPS."""
    profile = cProfile.Profile()
    _, _, _, frames, _ = pipeline(cfg, num_envs, make_gate("complete"), batches, text, profile=profile)
    stats = pstats.Stats(profile).stats
    groups: Counter[str] = Counter()

    def group(filename: str) -> str:
        return next((name for key, name in PROFILE_GROUPS if key in filename), "other Python")

    for (filename, _, _), (_, _, own, _, callers) in stats.items():
        if filename == "~" and callers:  # a C function: its time goes to whoever called it
            spread = sum(caller[2] for caller in callers.values()) or float(len(callers))
            for where, caller in callers.items():
                groups[group(where[0])] += own * ((caller[2] or 1.0 / len(callers)) / spread)
        else:
            groups[group(filename)] += own
    total = sum(groups.values())
    print(
        f"profile: num_envs={num_envs}, complete gate, text={text}, {frames} skill steps, "
        f"{1e3 * total / frames:.3f} ms per skill step under cProfile"
    )
    for name, seconds in groups.most_common():
        print(f"  {name:48s} {1e3 * seconds / frames:6.3f} ms/step  {100 * seconds / total:5.1f}%")
    pstats.Stats(profile).sort_stats("cumulative").print_stats(25)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=4)
    parser.add_argument("--batches", type=int, default=1, help="batches of online.episodes_per_batch per run")
    parser.add_argument(
        "--profile", action="store_true", help="cProfile the pipeline (after the measurements)"
    )
    args = parser.parse_args()
    cfg = load_config()
    torch.set_num_threads(cfg.torch_threads)  # as memctrl.train does
    median = statistics.median
    headline = None
    train_text = bool(cfg.collector.text_observation)  # what online training carries
    variants = [(n, gate, train_text) for n in (cfg.env.num_envs, 1) for gate in GATES]
    variants.append((cfg.env.num_envs, "complete", not train_text))  # what the description text costs
    for num_envs, gate, text in variants:
        runs = [compare(cfg, num_envs, gate, args.batches, seed=r, text=text) for r in range(args.repeats)]
        if not all(run["same"] for run in runs):
            raise RuntimeError(
                f"num_envs={num_envs}, {gate}: the bare loop played other episodes than the pipeline"
            )
        keys = ("steps", "wall", "cpu", "bare_wall", "bare_cpu", "construction")
        m = {key: median(run[key] for run in runs) for key in keys}
        ratio_cpu = median(run["bare_cpu"] / run["cpu"] for run in runs)
        ratio_wall = median(run["bare_wall"] / run["wall"] for run in runs)
        print(f"num_envs={num_envs:<2d} gate={gate:8s} text={text!s:5s} steps/run={m['steps']:.0f}  "
              f"bare {m['bare_wall']:4.0f}/s wall {m['bare_cpu']:4.0f}/s cpu  "
              f"pipeline {m['wall']:4.0f}/s wall {m['cpu']:4.0f}/s cpu  "
              f"bare/pipeline {ratio_wall:.2f} wall {ratio_cpu:.2f} cpu  "
              f"(collector construction {m['construction']:.2f} s, not timed)", flush=True)  # fmt: skip
        if num_envs == cfg.env.num_envs and gate == "complete" and text == train_text:
            headline = ratio_cpu
    print("same_episodes: True (every pipeline episode was played identically by the bare loop)")
    if args.profile:
        for num_envs in (cfg.env.num_envs, 1):
            print_profile(cfg, num_envs, args.batches, train_text)
    print(f"pipeline_overhead_ratio: {headline:.3f}")


if __name__ == "__main__":
    main()
