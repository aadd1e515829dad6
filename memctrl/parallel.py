"""Expert collection and evaluation in worker processes (``collector.num_workers > 1``).

Both stages split into independent jobs (an expert chunk; one method on one subset), each seeded by its position,
so the workers produce what one process would: expert chunks byte for byte, evaluation for every gate but the
``random_*`` controls (whose generator then restarts per subset). Each worker builds its own backbone from the
config once (a real MLLM per worker, as with the online collectors) and keeps it for the jobs it runs. A stage
that calls ``run_jobs`` several times (evaluation: once per method, because a random control's keep rate comes from
its head's summary) shares one ``worker_pool`` across the calls, so the workers start, and build their backbones,
once per stage instead of once per call.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager, nullcontext
from multiprocessing import get_context
from typing import Any

from omegaconf import DictConfig, OmegaConf

_WORKER_BACKBONE: Any = None  # one per worker process, built on its first job


@contextmanager
def worker_pool(cfg: DictConfig) -> Iterator[ProcessPoolExecutor | None]:
    """``collector.num_workers`` spawned worker processes for the ``run_jobs`` calls of one stage (``None`` when
    ``num_workers`` is 1: the jobs then run in this process); they end when the block does."""
    if cfg.collector.num_workers <= 1:
        yield None
        return
    with ProcessPoolExecutor(cfg.collector.num_workers, mp_context=get_context("spawn")) as pool:
        yield pool


def run_jobs(
    cfg: DictConfig,
    job: Callable[..., Any],
    args: Sequence[tuple],
    backbone: Any,
    *,
    on_episode: Callable[[], None] | None = None,
    sizes: Sequence[int] | None = None,
    on_done: Callable[[int], None] | None = None,
    pool: ProcessPoolExecutor | None = None,
) -> list[Any]:
    """``job(cfg, backbone, *a, on_episode=...)`` for every ``a`` in ``args``: here with ``backbone`` and
    ``on_episode`` (called after each episode) when ``num_workers`` is 1, else in ``collector.num_workers`` spawned
    processes (``pool``'s, from :func:`worker_pool`, or ones started for this call), each with its own backbone,
    where ``on_done(sizes[j])`` reports job ``j``'s episodes as it ends."""
    if cfg.collector.num_workers <= 1 or len(args) <= 1:
        return [job(cfg, backbone, *a, on_episode=on_episode) for a in args]
    container = OmegaConf.to_container(cfg, resolve=True)
    with worker_pool(cfg) if pool is None else nullcontext(pool) as workers:
        futures = {workers.submit(_in_worker, container, job, a): j for j, a in enumerate(args)}
        for future in as_completed(futures):
            if on_done is not None and sizes is not None:
                on_done(sizes[futures[future]])
        return [future.result() for future in futures]


def _in_worker(container: dict, job: Callable[..., Any], args: tuple) -> Any:
    global _WORKER_BACKBONE
    import torch

    from memctrl.factories import make_backbone

    cfg = OmegaConf.create(container)
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    if _WORKER_BACKBONE is None:
        _WORKER_BACKBONE = make_backbone(cfg.backbone)
    return job(cfg, _WORKER_BACKBONE, *args, on_episode=None)
