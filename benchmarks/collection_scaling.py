"""Collection scaling on this machine: complete episodes per second with 1 worker vs 2 worker processes, and
as the number of sub-episodes per env (``env.num_envs``) grows in one process.

Everything goes through ``make_online_collector`` with a ``MemoryEnvFactory`` built from the default config
and μ (a fresh ``MemoryHead`` actor, sampled, as in online training), batches of ``online.episodes_per_batch``
complete episodes. 1 worker is torchrl's ``Collector`` in this process; 2 workers is ``MultiSyncCollector``
with two spawned processes, each with its own ``MemoryControlEnv`` of ``env.num_envs`` sub-episodes and its
own agent. Start-up (spawning, imports, building envs, the first batch) is timed apart; then ``--windows``
windows of ``--batches`` batches are timed on the wall clock, round-robin over the collectors being compared,
so that load drift on the shared cores hits them alike. A window's rate is the env steps the collector took
(``collector._frames``, work in flight included) per second, turned into episodes per second by the mean
episode length it yielded; figures are medians over windows (the speedup: over per-window ratios). All
collectors share one μ, so they play the same kind of episodes. For each window the CPU seconds this process
and each worker burned per wall second are read from ``/proc`` (``cores_in_use``).

Why 2 workers are not 2x here (``cores_in_use`` shows it): ``MultiSyncCollector`` is synchronous. The workers
collect only when asked, so while the main process receives their steps, concatenates them (strings included)
and assembles complete episodes (about 0.2 of a core here), both workers wait, and every batch also waits for
the slower worker; and the main process and other engineers' jobs share the same 2 cores (the load average is
printed). The workers end up with about 0.7-0.8 of a core each, not 1. With a free core per worker plus one
for the trainer, and a 7B MLLM making each step far costlier than the main process's share, the speedup
approaches the number of workers; ``collector.sync=false`` (``MultiAsyncCollector``) drops the wait for the
slower worker.

The scaling table runs one process (``num_workers=1``) with ``env.num_envs`` = 1, 4, 16: the planner has no
batched forward, so more sub-episodes only amortize torchrl's and TensorDict's per-step cost (a real MLLM
would also batch its forward over them).

    python benchmarks/collection_scaling.py [--batches 2] [--windows 5]

Headline (last line): ``collection_speedup_2_workers: VALUE`` (2-worker over 1-worker episodes per second).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig, OmegaConf

from collectors.online import MemoryEnvFactory, make_online_collector
from memctrl.factories import make_memory_env
from memctrl.heads import MemoryHead, make_memory_actor

CONFIG_DIR = str(Path(__file__).resolve().parents[1] / "configs")
CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


def load_config(overrides: list[str]) -> DictConfig:
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        return compose(config_name="default", overrides=overrides)


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` so far (Linux ``/proc``)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLOCK_TICKS  # utime, stime


class Timed:
    """One collector, measured window by window: env steps per wall second (its ``_frames``, so work still in
    flight counts), cores in use, and the mean episode length of what it yields."""

    def __init__(self, cfg: DictConfig, actor: object, num_workers: int) -> None:
        container = OmegaConf.to_container(cfg, resolve=True)
        factory = MemoryEnvFactory(make_memory_env, container, list(cfg.subsets), "train")
        start = time.perf_counter()
        episodes = cfg.online.episodes_per_batch
        self.collector = make_online_collector(factory, actor, episodes_per_batch=episodes,
                                               num_workers=num_workers, seed=cfg.seed)  # fmt: skip
        self.batches = iter(self.collector)
        next(self.batches)  # warm-up: the first batch also pays the workers' first resets
        self.startup_s = time.perf_counter() - start
        self.pids = [os.getpid(), *(proc.pid for proc in getattr(self.collector, "procs", []))]
        self.steps_per_s: list[float] = []
        self.cores: list[list[float]] = []  # per window: this process, then each worker
        self.episodes = self.episode_steps = 0

    def window(self, batches: int) -> None:
        cpu0, frames0, wall0 = (
            [cpu_seconds(pid) for pid in self.pids],
            self.collector._frames,
            time.perf_counter(),
        )
        for _ in range(batches):
            batch = next(self.batches)
            self.episodes += int(batch["next", "done"].sum())
            self.episode_steps += batch.shape[0]
        wall = time.perf_counter() - wall0
        self.steps_per_s.append((self.collector._frames - frames0) / wall)
        self.cores.append([(cpu_seconds(pid) - c) / wall for pid, c in zip(self.pids, cpu0, strict=True)])

    def episodes_per_s(self) -> list[float]:
        mean_length = self.episode_steps / self.episodes
        return [rate / mean_length for rate in self.steps_per_s]

    def close(self) -> None:
        self.collector.shutdown()
        # torchrl 0.14.1 leaves the workers' weight-sync scheme to __del__, which hangs if it runs at exit.
        for scheme in (self.collector._weight_sync_schemes or {}).values():
            scheme.shutdown()


def measure(configs: dict[str, tuple[DictConfig, int]], batches: int, windows: int) -> dict[str, Timed]:
    """Build every collector, then time their windows round-robin (load drift on shared cores hits all alike).

    Idle collectors cost nothing meanwhile: ``MultiSyncCollector``'s workers wait for the next request."""
    torch.manual_seed(0)  # one μ for all of them: the same kind of episodes
    actor = make_memory_actor(MemoryHead(load_config([]).backbone.embedding_dim))
    timed: dict[str, Timed] = {}
    try:
        for name, (cfg, num_workers) in configs.items():
            timed[name] = Timed(cfg, actor, num_workers)
        for _ in range(windows):
            for t in timed.values():
                t.window(batches)
    finally:
        for t in timed.values():
            t.close()
    return timed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, default=2, help="batches per timed window")
    parser.add_argument("--windows", type=int, default=5, help="timed windows per collector")
    args = parser.parse_args()
    cfg = load_config([])
    torch.set_num_threads(cfg.torch_threads)  # as memctrl.train does; torchrl gives each worker 1 thread
    median = statistics.median
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} (1 min) before starting; "
          f"env.num_envs={cfg.env.num_envs}, "
          f"online.episodes_per_batch={cfg.online.episodes_per_batch}")  # fmt: skip

    workers = measure({"1": (cfg, 1), "2": (cfg, 2)}, args.batches, args.windows)
    cores_of = {}
    for name, t in workers.items():
        cores = cores_of[name] = [median(window[i] for window in t.cores) for i in range(len(t.pids))]
        per_process = " + ".join(f"{c:.2f}" for c in cores[1:]) if len(cores) > 1 else f"{cores[0]:.2f}"
        print(f"workers={name}: {median(t.episodes_per_s()):.2f} episodes/s "
              f"(windows: {', '.join(f'{r:.1f}' for r in t.episodes_per_s())}), "
              f"start-up + first batch {t.startup_s:.1f} s, cores_in_use {sum(cores):.2f} "
              f"(main process {cores[0]:.2f}; collecting {per_process})", flush=True)  # fmt: skip
    speedups = [
        two / one
        for one, two in zip(workers["1"].episodes_per_s(), workers["2"].episodes_per_s(), strict=True)
    ]
    # MultiSyncCollector.shutdown() resets torch's threads (to 1 + workers, capped): back to the config's.
    torch.set_num_threads(cfg.torch_threads)

    table = measure(
        {str(n): (load_config([f"env.num_envs={n}"]), 1) for n in (1, 4, 16)}, args.batches, args.windows
    )
    print("envs_per_worker  episodes/s  steps/s  (1 process)")
    for name, t in table.items():
        print(f"{name:>15s}  {median(t.episodes_per_s()):10.2f}  {median(t.steps_per_s):7.0f}", flush=True)
    main_cores, *worker_cores = cores_of["2"]
    print(f"why not 2x: the 2 workers got {sum(worker_cores):.2f} of {os.cpu_count()} cores; "
          f"MultiSyncCollector idles them while the main process ({main_cores:.2f} cores) assembles each "
          f"batch and while the slower one finishes; other jobs share the cores "
          f"(load average {os.getloadavg()[0]:.2f} at the end)")  # fmt: skip
    print(f"collection_speedup_2_workers: {median(speedups):.2f}")


if __name__ == "__main__":
    main()
