from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from losses import MemoryBCELoss, MemoryReinforceLoss
from memctrl.heads import MemoryHead, make_memory_actor


def _episodes(rewards: list[list[float]], dim: int = 6) -> TensorDict:
    """Flat ("cat") layout of complete episodes with the given per-step rewards."""
    reward = torch.tensor([r for ep in rewards for r in ep]).unsqueeze(-1)
    done = torch.tensor([t == len(ep) - 1 for ep in rewards for t in range(len(ep))]).unsqueeze(-1)
    n = reward.shape[0]
    td = TensorDict(embedding=torch.randn(n, dim), action=(torch.rand(n, 1) < 0.5).float(), batch_size=[n])
    td["next", "reward"] = reward
    td["next", "done"] = done
    return td


def _grads(module) -> list[torch.Tensor]:
    return [p.grad.clone() if p.grad is not None else torch.zeros_like(p) for p in module.parameters()]


def test_zero_advantage_gives_zero_gradient():
    # Every step has the same return, so A = G - mean(G) = 0 everywhere.
    loss = MemoryReinforceLoss(
        make_memory_actor(MemoryHead(6, hidden_dim=8)), gamma=1.0, normalize_advantage=False
    )
    out = loss(_episodes([[1.0], [1.0], [1.0]]))
    (out["loss_actor"] + out["loss_entropy"]).backward()
    assert all(torch.count_nonzero(g) == 0 for g in _grads(loss))


def test_monte_carlo_returns_split_on_episode_ends():
    loss = MemoryReinforceLoss(make_memory_actor(MemoryHead(6)), gamma=0.5)
    td = _episodes([[1.0, 1.0, 2.0], [3.0]])
    loss(td)
    torch.testing.assert_close(td["return"].squeeze(-1), torch.tensor([1 + 0.5 + 0.5, 1 + 1.0, 2.0, 3.0]))


def test_reinforce_raises_the_probability_of_rewarded_decisions():
    torch.manual_seed(0)
    head = MemoryHead(4, hidden_dim=16)
    loss = MemoryReinforceLoss(make_memory_actor(head), gamma=1.0)
    optim = torch.optim.Adam(loss.parameters(), lr=1e-2)
    x = torch.randn(1, 4)
    for _ in range(60):  # one-step episodes: keeping earns 1, discarding 0
        action = (torch.rand(64, 1) < torch.sigmoid(head(x)).detach()).float()
        td = TensorDict(embedding=x.expand(64, 4), action=action, batch_size=[64])
        td["next", "reward"] = action.clone()
        td["next", "done"] = torch.ones(64, 1, dtype=torch.bool)
        optim.zero_grad()
        loss(td)["loss_actor"].backward()
        optim.step()
    assert torch.sigmoid(head(x)).item() > 0.9


def test_bce_reaches_high_accuracy_on_a_separable_set():
    torch.manual_seed(0)
    x = torch.randn(512, 6)
    label = (x[:, :1] + x[:, 1:2] > 0).float()
    td = TensorDict(embedding=x, label=label, batch_size=[512])
    loss = MemoryBCELoss(make_memory_actor(MemoryHead(6, hidden_dim=32)))
    optim = torch.optim.Adam(loss.parameters(), lr=1e-3)  # the paper's learning rate
    for _ in range(300):
        optim.zero_grad()
        loss(td)["loss_bce"].backward()
        optim.step()
    assert loss(td)["accuracy"].item() > 0.95


def test_balanced_class_weight_equalises_the_classes():
    loss = MemoryBCELoss(make_memory_actor(MemoryHead(6)), reduction="none")
    td = TensorDict(
        embedding=torch.randn(4, 6), label=torch.tensor([[1.0], [1.0], [1.0], [0.0]]), batch_size=[4]
    )
    per_sample = loss(td)["loss_bce"]
    head_logits = loss.actor_network.get_dist(td).logits
    bce = torch.nn.functional.binary_cross_entropy_with_logits(head_logits, td["label"], reduction="none")
    weights = (per_sample / bce).squeeze(-1)
    torch.testing.assert_close(weights, torch.tensor([2 / 3, 2 / 3, 2 / 3, 2.0]))


@pytest.mark.parametrize("cls", [MemoryReinforceLoss, MemoryBCELoss])
def test_set_keys_renames_and_rejects_unknown(cls):
    loss = cls(make_memory_actor(MemoryHead(6)))
    key = "action" if cls is MemoryReinforceLoss else "label"
    loss.set_keys(**{key: "my_key"})
    assert "my_key" in loss.in_keys
    with pytest.raises(ValueError):
        loss.set_keys(not_a_key="x")


def test_bad_options_name_the_valid_ones():
    with pytest.raises(ValueError, match="baseline must be one of"):
        MemoryReinforceLoss(make_memory_actor(MemoryHead(6)), baseline="critic")
    with pytest.raises(ValueError, match="class_weight must be one of"):
        MemoryBCELoss(make_memory_actor(MemoryHead(6)), class_weight="auto")


def test_value_baseline_fits_a_critic_and_credits_decisions_against_it():
    from torchrl.modules import MLP, ValueOperator

    critic = ValueOperator(MLP(in_features=6, out_features=1, num_cells=[16]), in_keys=["embedding"])
    loss = MemoryReinforceLoss(make_memory_actor(MemoryHead(6)), gamma=1.0, baseline="value",
                               critic_network=critic, normalize_advantage=False)  # fmt: skip
    td = _episodes([[1.0, 0.0], [2.0]])
    out = loss(td)
    value = critic(td.select("embedding"))["state_value"]
    torch.testing.assert_close(out["loss_value"], (value - td["return"]).pow(2).mean())
    optim = torch.optim.Adam(critic.parameters(), lr=1e-2)
    for _ in range(300):  # the critic learns the returns of these states
        optim.zero_grad()
        loss(td)["loss_value"].backward()
        optim.step()
    assert loss(td)["loss_value"].item() < 1e-3
    # With V(e) = G the advantage vanishes: no actor gradient.
    loss.actor_network.zero_grad()
    loss(td)["loss_actor"].backward()
    assert all(g.abs().max() < 0.05 for g in _grads(loss.actor_network))
    with pytest.raises(ValueError, match="baseline='value' needs a critic_network"):
        MemoryReinforceLoss(make_memory_actor(MemoryHead(6)), baseline="value")


def test_leave_one_out_baseline_credits_each_rollout_against_the_others_of_its_episode():
    from losses.reinforce import leave_one_out_baseline

    # Episode 7 played three times (returns-to-go [3, 2, 1], [1], [2, 1]) and episode 9 once.
    returns = torch.tensor([3.0, 2.0, 1.0, 1.0, 2.0, 1.0, 5.0]).unsqueeze(-1)
    done = torch.tensor([False, False, True, True, False, True, True]).unsqueeze(-1)
    group = torch.tensor([7, 7, 7, 7, 7, 7, 9]).unsqueeze(-1)
    baseline = leave_one_out_baseline(returns, done, group).squeeze(-1)
    # Step t of a rollout: the mean of the other two at step t, counting 0 past an episode's end.
    expected = [(1 + 2) / 2, (0 + 1) / 2, (0 + 0) / 2, (3 + 2) / 2, (3 + 1) / 2, (2 + 0) / 2]
    torch.testing.assert_close(baseline[:6], torch.tensor(expected))
    assert baseline[6].item() == pytest.approx(returns.mean().item())  # alone in its group: the batch mean
    # Rollouts of one episode with equal returns give zero advantage, hence no gradient.
    loss = MemoryReinforceLoss(make_memory_actor(MemoryHead(6, hidden_dim=8)), gamma=1.0, baseline="loo",
                               normalize_advantage=False)  # fmt: skip
    td = _episodes([[1.0, 2.0], [1.0, 2.0]])
    td["episode_group"] = torch.ones(4, 1, dtype=torch.int64)
    (loss(td)["loss_actor"]).backward()
    assert all(torch.count_nonzero(g) == 0 for g in _grads(loss))
    assert "episode_group" in loss.in_keys
    with pytest.raises(KeyError, match="collect with MemoryControlEnv\\(group_size > 1\\)"):
        loss(_episodes([[1.0], [2.0]]))
    with pytest.raises(ValueError, match="must end with done"):
        leave_one_out_baseline(returns, torch.zeros_like(done), group)
