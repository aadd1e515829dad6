"""Online rollouts of the frozen agent + memory head with torchrl's collectors, in complete episodes.

REINFORCE needs Monte-Carlo returns over whole episodes, and fixed-frame batches cut them, so
batches are ``trajs_per_batch`` complete episodes laid flat (``traj_format="cat"``).

``num_workers > 1`` runs torchrl's ``MultiSyncCollector`` (or ``MultiAsyncCollector``) with one process per
worker, each building its own ``MemoryControlEnv`` and agent from the config (``MemoryEnvFactory``); the batches
come back to the main process, which is where any buffer is extended (strings do not survive shared buffers,
in torchrl 0.14). ``backend: ray`` hands the same factory to torchrl's ``RayCollector``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

from omegaconf import OmegaConf
from torchrl.collectors import Collector, MultiAsyncCollector, MultiSyncCollector

MAX_EPISODE_STEPS = 30  # EmbodiedBench's (and BabyAI-EB's) per-episode step limit
BACKENDS = ("local", "ray")


@dataclass
class MemoryEnvFactory:
    """A picklable ``MemoryControlEnv`` builder, so worker processes build their own env and agent.

    Attributes:
        build: the builder the caller hands in, a module-level function (so it pickles by reference) called as
            ``build(cfg, eval_set=, split=, text_observation=, seed=, group_size=)``; the pipeline passes
            ``memctrl.factories.make_memory_env``.
        cfg: the run's config as a plain container (``OmegaConf.to_container(cfg, resolve=True)``).
        eval_set: the subsets spread over the env's sub-episodes.
        split: ``"train"`` or ``"eval"``.
        text_observation: carry the description text (``MemoryControlEnv``'s argument).
        group_size: rollouts per episode (``MemoryControlEnv``'s argument).
    """

    build: Callable[..., Any]
    cfg: dict
    eval_set: list[str]
    split: str = "train"
    text_observation: bool = True
    group_size: int = 1

    def __call__(self, seed: int = 0) -> Any:
        return self.build(OmegaConf.create(self.cfg), eval_set=self.eval_set, split=self.split,
                          text_observation=self.text_observation, seed=seed, group_size=self.group_size)  # fmt: skip


def make_online_collector(
    env: Any,
    policy: Any,
    *,
    episodes_per_batch: int,
    num_workers: int = 1,
    sync: bool = True,
    backend: Literal["local", "ray"] = "local",
    seed: int = 0,
) -> Any:
    """A collector yielding ``episodes_per_batch`` complete episodes per batch, flat.

    Args:
        env: a ``MemoryControlEnv`` (one process), or a ``MemoryEnvFactory`` (required when
            ``num_workers > 1`` or ``backend="ray"``: each worker builds its own).
        policy: μ as a ``ProbabilisticActor``; sampled (``ExplorationType.RANDOM``, the collectors' default).

    Keyword Args:
        episodes_per_batch: complete episodes per yielded batch (over all workers).
        num_workers: worker processes; 1 collects in this process.
        sync: ``MultiSyncCollector`` (every worker contributes to each batch) or ``MultiAsyncCollector``.
        backend: ``"local"`` processes or a ``"ray"`` cluster (``pip install 'memctrl[ray]'``).
        seed: worker w's env is seeded ``seed + w``.
    """
    if backend not in BACKENDS:
        raise ValueError(f"collector.backend must be one of {BACKENDS}, got {backend!r}")
    common = {
        "trajs_per_batch": episodes_per_batch,
        "traj_format": "cat",
        "auto_register_policy_transforms": False,
    }
    # An upper bound on the steps of a batch; trajs_per_batch decides when it is yielded.
    frames = episodes_per_batch * MAX_EPISODE_STEPS
    if backend == "local" and num_workers <= 1:
        return Collector(env if not isinstance(env, MemoryEnvFactory) else env(seed), policy,
                         frames_per_batch=frames, **common)  # fmt: skip
    if not isinstance(env, MemoryEnvFactory):
        raise TypeError(
            "several workers need a MemoryEnvFactory (each builds its own env and agent), got an env"
        )
    if backend == "ray":
        from torchrl.collectors.distributed import RayCollector

        try:
            import ray  # noqa: F401  (RayCollector imports it only when it starts)
        except ImportError as err:
            from memctrl.errors import MissingDependencyError

            raise MissingDependencyError(
                "collector.backend=ray needs the ray package: pip install 'memctrl[ray]' (or collector.backend=local)"
            ) from err

        # RayCollector's sync mode torch.stack()s the workers' batches, which differ in length (complete episodes)
        # and would hold num_workers * episodes_per_batch episodes: each yielded batch is one worker's instead.
        if sync and num_workers > 1:
            raise ValueError(
                "collector.backend=ray with collector.num_workers > 1 needs collector.sync=false: RayCollector's "
                "sync mode stacks the workers' batches, and batches of complete episodes differ in length"
            )
        collector = RayCollector(
            [env] * num_workers, policy, frames_per_batch=frames, sync=False, collector_class=Collector,
            total_frames=2**62,  # RayCollector stops at once on -1 (the others read it as "forever")
            collector_kwargs=[{"create_env_kwargs": {"seed": seed + w}, **common} for w in range(num_workers)],
        )  # fmt: skip
        collector.update_policy_weights_()  # the first sync: RayCollector warns when iterated before one
        return collector
    multi = MultiSyncCollector if sync else MultiAsyncCollector
    return multi(
        [env] * num_workers,
        policy,
        frames_per_batch=frames,
        create_env_kwargs=[{"seed": seed + w} for w in range(num_workers)],
        **common,
    )


def shutdown_collector(collector: Any) -> None:
    """``collector.shutdown()`` and its weight-sync schemes'.

    torchrl 0.14.1's multi-process collectors leave their ``SharedMemWeightSyncScheme`` to ``__del__``, whose queue
    put never returns when it runs at interpreter exit; after an exception the traceback keeps the collector alive
    until then, so the process hangs instead of exiting.
    """
    collector.shutdown()
    for scheme in (collector._weight_sync_schemes or {}).values():
        scheme.shutdown()
