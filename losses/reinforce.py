"""REINFORCE for the memory head: μ's Bernoulli keep/discard decisions scored by Monte-Carlo returns.

torchrl's ``ReinforceLoss`` needs a critic; the paper's online μ is trained with plain REINFORCE, so this is its
own ``LossModule``, shaped like torchrl's (``_AcceptedKeys``, ``set_keys``, ``loss_*`` outputs) and the mirror of
``MemoryBCELoss`` line for line. Input: complete episodes, flat (``traj_format="cat"``, ``[N]``) or padded
(``[B, T]`` with ``("collector", "mask")``); the return is ``G_t = Σ_k γ^k R_{t+k}`` within each episode.

Baselines: ``"mean"`` (the batch's mean return), ``"none"``, ``"value"``: a critic ``V(e_t)`` (any module writing
``state_value``, e.g. torchrl's ``ValueOperator``) fitted to ``G_t`` by ``loss_value`` (mean squared error) and
subtracted, so a decision is credited with how much better its return was than usual *from that state*, or
``"loo"``: leave-one-out over rollouts of the same episode (RLOO). With ``MemoryControlEnv(group_size=K)`` each
episode is played K times, and step t of one rollout is credited against the mean return-to-go at step t of the
other rollouts of that episode (0 where one has already ended). They share the world and the instruction but
not μ's decisions, so what an easy or a hard episode adds to every return cancels. A rollout whose partners are
not in the batch falls back to the batch mean. ``"loo"`` needs flat (``traj_format="cat"``) input.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule
from torchrl.objectives.value.functional import reward2go

BASELINES = ("mean", "none", "value", "loo")


class MemoryReinforceLoss(LossModule):
    """``loss_actor = -log μ(b_t | e_t) · A_t`` with ``A_t = G_t - baseline`` (optionally normalised),
    plus ``loss_entropy = -entropy_coeff · H[μ(· | e_t)]`` (and ``loss_value`` with the ``"value"`` baseline).

    Args:
        actor_network: μ as a Bernoulli ``ProbabilisticActor`` (``memctrl.heads.make_memory_actor``).

    Keyword Args:
        gamma: discount of the Monte-Carlo return.
        baseline: ``"mean"`` subtracts the batch's mean return; ``"none"`` subtracts nothing; ``"value"``
            subtracts ``critic_network``'s ``V(e_t)``; ``"loo"`` the other rollouts' of the same episode.
        critic_network: the critic for ``baseline="value"`` (reads the actor's input, writes ``state_value``).
        normalize_advantage: divide advantages by their std (and centre them).
        entropy_coeff: weight of the entropy bonus.
        reduction: ``"mean"``, ``"sum"`` or ``"none"``.

    Examples:
        >>> from memctrl.heads import MemoryHead, make_memory_actor
        >>> loss = MemoryReinforceLoss(make_memory_actor(MemoryHead(8)), gamma=0.9)
        >>> td = TensorDict(embedding=torch.randn(4, 8), action=torch.ones(4, 1), batch_size=[4])
        >>> td["next", "reward"] = torch.ones(4, 1)
        >>> td["next", "done"] = torch.tensor([[False], [True], [False], [True]])
        >>> sorted(loss(td).keys())
        ['entropy', 'loss_actor', 'loss_entropy', 'mean_return']
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read from the input.

        Attributes:
            action: the sampled decision b.
            reward: the per-step reward R.
            done: the episode-end flag splitting the returns.
            value_target: where the Monte-Carlo return is written.
            value: the critic's output ``V(e_t)`` (``baseline="value"``).
            group: the id shared by the rollouts of one episode (``baseline="loo"``).
        """

        action: NestedKey = "action"
        reward: NestedKey = ("next", "reward")
        done: NestedKey = ("next", "done")
        value_target: NestedKey = "return"
        value: NestedKey = "state_value"
        group: NestedKey = "episode_group"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    actor_network: ProbabilisticTensorDictSequential
    critic_network: TensorDictModuleBase | None
    out_keys = ["loss_actor", "loss_entropy", "entropy", "mean_return"]

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential,
        *,
        gamma: float = 0.99,
        baseline: Literal["mean", "none", "value", "loo"] = "mean",
        critic_network: TensorDictModuleBase | None = None,
        normalize_advantage: bool = True,
        entropy_coeff: float = 0.0,
        reduction: Literal["mean", "sum", "none"] = "mean",
    ) -> None:
        if baseline not in BASELINES:
            raise ValueError(f"baseline must be one of {BASELINES}, got {baseline!r}")
        if (baseline == "value") != (critic_network is not None):
            raise ValueError("baseline='value' needs a critic_network, and only it uses one")
        super().__init__()
        self.actor_network = actor_network
        self.critic_network = critic_network
        self.gamma = gamma
        self.baseline = baseline
        self.normalize_advantage = normalize_advantage
        self.register_buffer("entropy_coeff", torch.tensor(float(entropy_coeff)))
        self.reduction = reduction

    @property
    def in_keys(self) -> list[NestedKey]:
        # A live property, so set_keys(...) is always reflected: torchrl's own loss modules resolve keys the same way.
        keys = self.tensor_keys
        group = [keys.group] if self.baseline == "loo" else []
        return [*self.actor_network.in_keys, keys.action, keys.reward, keys.done, *group]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # no value estimator: returns are Monte-Carlo

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        keys = self.tensor_keys
        returns = reward2go(
            tensordict.get(keys.reward), tensordict.get(keys.done), self.gamma, time_dim=-2
        )  # (..., T, 1) or flat (N, 1)
        tensordict.set(keys.value_target, returns)
        loss_value = None
        if self.baseline == "value":
            value = self.critic_network(tensordict.select(*self.critic_network.in_keys)).get(keys.value)
            loss_value = self._reduce_loss((value - returns).pow(2), tensordict)
            advantage = returns - value.detach()
        elif self.baseline == "mean":
            advantage = returns - returns.mean()
        elif self.baseline == "loo":
            if keys.group not in tensordict.keys(include_nested=True):
                raise KeyError(
                    f"baseline='loo' reads {keys.group!r}, the id shared by rollouts of one episode: collect with "
                    f"MemoryControlEnv(group_size > 1) (online.group_size), or set_keys(group=...)"
                )
            advantage = returns - leave_one_out_baseline(
                returns, tensordict.get(keys.done), tensordict.get(keys.group)
            )
        else:
            advantage = returns
        if self.normalize_advantage and advantage.numel() > 1:
            advantage = (advantage - advantage.mean()) / (advantage.std() + 1e-8)
        dist = self.actor_network.get_dist(tensordict)
        log_prob = dist.log_prob(tensordict.get(keys.action))  # (..., 1)
        entropy = dist.entropy()
        loss_actor = self._reduce_loss(-log_prob * advantage.detach(), tensordict)
        loss_entropy = -self.entropy_coeff * self._reduce_loss(entropy, tensordict)
        out = TensorDict(
            loss_actor=loss_actor,
            loss_entropy=loss_entropy,
            entropy=entropy.detach().mean(),
            mean_return=returns.detach().mean(),
        )
        if loss_value is not None:
            out["loss_value"] = loss_value
        return out


def leave_one_out_baseline(returns: torch.Tensor, done: torch.Tensor, group: torch.Tensor) -> torch.Tensor:
    """``b_t`` of every step of flat, complete episodes (``(N, 1)`` each, episodes delimited by ``done``): the mean
    return-to-go at the same step t of the *other* episodes with the same ``group`` id (0 past one's end), or the
    batch's mean return for an episode alone in its group."""
    if returns.ndim != 2:
        raise ValueError(
            f"baseline='loo' needs flat (N, 1) episodes (traj_format='cat'), got {tuple(returns.shape)}"
        )
    done = done.reshape(-1)
    if not done[-1]:
        raise ValueError("baseline='loo' needs complete episodes: the batch must end with done")
    episode = torch.cat(
        [done.new_zeros(1, dtype=torch.long), done[:-1].long().cumsum(0)]
    )  # (N,) episode of a step
    starts = torch.cat(
        [done.new_zeros(1, dtype=torch.long), done[:-1].nonzero().squeeze(-1) + 1]
    )  # (episodes,)
    t = torch.arange(done.numel()) - starts[episode]  # (N,) step within its episode
    padded = returns.new_zeros(len(starts), int(t.max()) + 1)  # (episodes, T_max), 0 past an episode's end
    padded[episode, t] = returns[:, 0]
    groups = group.reshape(-1)[starts]  # each episode's id, read at its first step
    same = groups[:, None] == groups[None, :]  # (episodes, episodes)
    partners = same.sum(-1, keepdim=True) - 1  # other rollouts of the same episode
    others = (same.to(returns.dtype) @ padded - padded) / partners.clamp_min(1)  # (episodes, T_max)
    others = torch.where(partners > 0, others, returns.mean())
    return others[episode, t].unsqueeze(-1)  # (N, 1)
