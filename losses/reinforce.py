"""REINFORCE for the memory head: μ's Bernoulli keep/discard decisions scored by Monte-Carlo returns.

torchrl's ``ReinforceLoss`` needs a critic; the paper's online μ is trained with plain REINFORCE, so this is its
own ``LossModule``, shaped like torchrl's (``_AcceptedKeys``, ``set_keys``, ``loss_*`` outputs) and the mirror of
``MemoryBCELoss`` line for line. Input: complete episodes, flat (``traj_format="cat"``, ``[N]``) or padded
(``[B, T]`` with ``("collector", "mask")``); the return is ``G_t = Σ_k γ^k R_{t+k}`` within each episode.

Baselines: ``"mean"`` (the batch's mean return), ``"none"``, or ``"value"``: a critic ``V(e_t)`` (any module writing
``state_value``, e.g. torchrl's ``ValueOperator``) fitted to ``G_t`` by ``loss_value`` (mean squared error) and
subtracted, so a decision is credited with how much better its return was than usual *from that state*. Without
it, a step late in a successful episode looks good whatever it decided.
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

BASELINES = ("mean", "none", "value")


class MemoryReinforceLoss(LossModule):
    """``loss_actor = -log μ(b_t | e_t) · A_t`` with ``A_t = G_t - baseline`` (optionally normalised),
    plus ``loss_entropy = -entropy_coeff · H[μ(· | e_t)]`` (and ``loss_value`` with the ``"value"`` baseline).

    Args:
        actor_network: μ as a Bernoulli ``ProbabilisticActor`` (``memctrl.heads.make_memory_actor``).

    Keyword Args:
        gamma: discount of the Monte-Carlo return.
        baseline: ``"mean"`` subtracts the batch's mean return; ``"none"`` subtracts nothing; ``"value"``
            subtracts ``critic_network``'s ``V(e_t)``.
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
        """

        action: NestedKey = "action"
        reward: NestedKey = ("next", "reward")
        done: NestedKey = ("next", "done")
        value_target: NestedKey = "return"
        value: NestedKey = "state_value"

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
        baseline: Literal["mean", "none", "value"] = "mean",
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
        # A live property, so set_keys(...) is always reflected (see torchrl-0.14 notes §1).
        keys = self.tensor_keys
        return [*self.actor_network.in_keys, keys.action, keys.reward, keys.done]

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
