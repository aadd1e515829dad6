"""Collection in worker processes and on Ray: complete episodes, sane tensors, new weights in the workers."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from tensordict import TensorDictBase

from collectors.online import MAX_EPISODE_STEPS, MemoryEnvFactory, make_online_collector, shutdown_collector
from memctrl.envs.memory_env import paper_reward
from memctrl.factories import make_memory_env
from memctrl.heads import MemoryHead, make_memory_actor

CONFIG_DIR = str(Path(__file__).resolve().parents[1] / "configs")
EPISODES = 4  # complete episodes per batch
# Episodes in flight when the weights change finish in later batches with their old-weight steps (torchrl
# assembles complete episodes across internal batches): new weights show within a few batches, not the next.
MAX_STALE_BATCHES = 6


@pytest.fixture(scope="module")
def toy_cfg():
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        return compose(config_name="toy")


def make_factory(cfg) -> MemoryEnvFactory:
    container = OmegaConf.to_container(cfg, resolve=True)
    return MemoryEnvFactory(make_memory_env, container, list(cfg.subsets), "train")


def make_head(cfg) -> MemoryHead:
    torch.manual_seed(0)
    return MemoryHead(cfg.backbone.embedding_dim, hidden_dim=cfg.offline.hidden_dim)


def assert_complete_episodes(batch: TensorDictBase, episodes: int) -> None:
    """``episodes`` whole episodes laid flat: each trajectory id is one block ending in its only done."""
    traj_ids = batch["collector", "traj_ids"].reshape(-1)
    done = batch["next", "done"].reshape(-1)
    blocks, lengths = traj_ids.unique_consecutive(return_counts=True)
    assert len(blocks) == len(set(blocks.tolist())) == episodes, f"trajectory blocks {traj_ids.tolist()}"
    first = 0
    for length in lengths.tolist():
        rows = slice(first, first + length)
        assert done[rows].sum() == 1 and done[first + length - 1], (
            f"done {done[rows].tolist()} in one episode"
        )
        assert (batch["episode_index"][rows] == batch["episode_index"][first]).all(), "one episode, one index"
        assert length <= MAX_EPISODE_STEPS
        first += length


def assert_sane(batch: TensorDictBase, cfg) -> None:
    """The string-free tensors hold what ``MemoryControlEnv`` and μ write; the strings survive the workers."""
    tensors = batch.exclude("description", ("next", "description"))
    for key, value in tensors.items(include_nested=True, leaves_only=True):
        if value.is_floating_point():
            assert torch.isfinite(value).all(), f"non-finite {key}"
    action, logits = batch["action"], batch["logits"]
    assert set(action.unique().tolist()) <= {0.0, 1.0}
    expected = torch.distributions.Bernoulli(logits=logits).log_prob(action)
    torch.testing.assert_close(batch["action_log_prob"].reshape(expected.shape), expected)
    nxt = batch["next"]
    outcomes = zip(
        nxt["task_success"].reshape(-1).tolist(), nxt["action_valid"].reshape(-1).tolist(), strict=True
    )
    reward = [
        paper_reward(s, v, success_weight=cfg.reward.success_weight, valid_weight=cfg.reward.valid_weight,
                     valid_offset=cfg.reward.valid_offset)
        for s, v in outcomes
    ]  # fmt: skip
    torch.testing.assert_close(nxt["reward"].reshape(-1), torch.tensor(reward))
    assert torch.equal(nxt["terminated"], nxt["done"])
    assert (batch["embedding"].norm(dim=-1) > 0).all(), "every acted-on observation is embedded"
    done = nxt["done"].reshape(-1)
    assert (nxt["embedding"][done] == 0).all() and (nxt["embedding"][~done].norm(dim=-1) > 0).all()
    # torchrl 0.14: strings come back from the workers as written, not as the spec's example_data.
    assert all(text.startswith("You are in room") for text in batch["description"])


@pytest.fixture(scope="module")
def sync_collection(
    toy_cfg,
) -> Iterator[tuple[object, Iterator[TensorDictBase], MemoryHead, torch.optim.Optimizer]]:
    head = make_head(toy_cfg)
    optimizer = torch.optim.SGD(head.parameters(), lr=1.0)  # built before the collector, as in run_online
    collector = make_online_collector(make_factory(toy_cfg), make_memory_actor(head), num_workers=2,
                                      episodes_per_batch=EPISODES, seed=toy_cfg.seed)  # fmt: skip
    try:
        yield collector, iter(collector), head, optimizer
    finally:
        shutdown_collector(collector)


def test_two_workers_yield_complete_sane_episodes(sync_collection, toy_cfg):
    _, batches, _, _ = sync_collection
    for _ in range(3):
        batch = next(batches)
        assert batch.batch_dims == 1  # flat, traj_format="cat"
        assert_complete_episodes(batch, EPISODES)
        assert_sane(batch, toy_cfg)


def _first_batch_acting_with(head: MemoryHead, batches: Iterator[TensorDictBase]) -> TensorDictBase:
    """The first batch whose every step was acted on by ``head``'s current weights (its logits say which)."""
    for _ in range(MAX_STALE_BATCHES):
        batch = next(batches)
        with torch.no_grad():
            if torch.allclose(batch["logits"], head(batch["embedding"]), atol=1e-4):
                return batch
    raise AssertionError(f"workers still act with old weights {MAX_STALE_BATCHES} batches after the update")


def test_workers_act_with_weights_after_optimizer_step(sync_collection):
    collector, batches, head, optimizer = sync_collection
    assert 0.05 < next(batches)["action"].mean() < 0.95  # the fresh head keeps some, not all
    bias = head.net[-1].bias
    for target, keep_rate in ((20.0, 1.0), (-20.0, 0.0)):
        optimizer.zero_grad()
        (0.5 * (bias - target).pow(2).sum()).backward()  # one SGD step with lr 1 lands on the target
        optimizer.step()
        assert bias.item() == pytest.approx(target)
        collector.update_policy_weights_()
        batch = _first_batch_acting_with(head, batches)
        assert batch["action"].mean().item() == pytest.approx(keep_rate, abs=1e-6)


def test_async_workers_yield_complete_episodes(toy_cfg):
    actor = make_memory_actor(make_head(toy_cfg))
    collector = make_online_collector(make_factory(toy_cfg), actor, num_workers=2, sync=False,
                                      episodes_per_batch=EPISODES, seed=toy_cfg.seed)  # fmt: skip
    try:
        batches = iter(collector)
        for _ in range(2):
            batch = next(batches)
            assert_complete_episodes(batch, EPISODES)
            assert_sane(batch, toy_cfg)
    finally:
        shutdown_collector(collector)


def test_ray_backend_collects_complete_episodes(toy_cfg):
    import ray  # in the dev extra: the Ray path is tested, not skipped

    # A private single-node cluster on the loopback interface, torn down below; no dashboard, no driver logs.
    ray.init(
        address="local",
        num_cpus=2,
        include_dashboard=False,
        _node_ip_address="127.0.0.1",
        log_to_driver=False,
    )
    collector = None
    try:
        collector = make_online_collector(make_factory(toy_cfg), make_memory_actor(make_head(toy_cfg)),
                                          num_workers=1, episodes_per_batch=EPISODES, backend="ray",
                                          seed=toy_cfg.seed)  # fmt: skip
        batch = next(iter(collector), None)
        assert batch is not None, "RayCollector yielded no batch"
        assert_complete_episodes(batch, EPISODES)
        assert_sane(batch, toy_cfg)
    finally:
        if collector is not None:
            shutdown_collector(collector)
        ray.shutdown()


def test_ray_backend_refuses_sync_with_several_workers(toy_cfg):
    # RayCollector's sync mode stacks the workers' batches, which differ in length.
    with pytest.raises(ValueError, match="collector.sync=false"):
        make_online_collector(make_factory(toy_cfg), make_memory_actor(make_head(toy_cfg)), num_workers=2,
                              episodes_per_batch=EPISODES, backend="ray", seed=toy_cfg.seed)  # fmt: skip
