"""Binary cross-entropy for the memory head: μ's keep logit against the expert's labels (offline μ).

The mirror of ``MemoryReinforceLoss`` line for line: same attribute names, same order, torchrl ``LossModule``
conventions. The paper trains μ with BCE and Adam (lr 1e-3) on class-balanced expert labels; ``class_weight``
re-weights each batch so both classes count equally even when the sampler does not balance them, and
``sample_weight`` multiplies each sample's term by its own weight (the counterfactual labels' |Δ|).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import ProbabilisticTensorDictSequential
from tensordict.utils import NestedKey
from torch.nn.functional import binary_cross_entropy_with_logits
from torchrl.objectives import LossModule

CLASS_WEIGHTS = ("balanced", "none")


class MemoryBCELoss(LossModule):
    """``loss_bce = w · BCE(μ(e), y)``, each sample weighted by its class (``"balanced"``: ``N / (2 N_class)``) and,
    with ``sample_weight``, by its own weight ``w``.

    Args:
        actor_network: μ as a Bernoulli ``ProbabilisticActor`` (``memctrl.heads.make_memory_actor``).

    Keyword Args:
        class_weight: ``"balanced"`` weights the classes equally within each batch; ``"none"`` does not.
        sample_weight: multiply each sample's term by the input's ``weight`` (``(..., 1)``, non-negative).
        reduction: ``"mean"``, ``"sum"`` or ``"none"``.

    Examples:
        >>> from memctrl.heads import MemoryHead, make_memory_actor
        >>> loss = MemoryBCELoss(make_memory_actor(MemoryHead(8)))
        >>> td = TensorDict(embedding=torch.randn(4, 8), label=torch.tensor([[1.], [0.], [1.], [1.]]), batch_size=[4])
        >>> sorted(loss(td).keys())
        ['accuracy', 'keep_rate', 'loss_bce']
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read from the input.

        Attributes:
            label: the expert label y ∈ {0, 1} (float, ``(..., 1)``).
            weight: the per-sample weight w (float, ``(..., 1)``), read only with ``sample_weight=True``.
        """

        label: NestedKey = "label"
        weight: NestedKey = "weight"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    actor_network: ProbabilisticTensorDictSequential
    out_keys = ["loss_bce", "accuracy", "keep_rate"]

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential,
        *,
        class_weight: Literal["balanced", "none"] = "balanced",
        sample_weight: bool = False,
        reduction: Literal["mean", "sum", "none"] = "mean",
    ) -> None:
        if class_weight not in CLASS_WEIGHTS:
            raise ValueError(f"class_weight must be one of {CLASS_WEIGHTS}, got {class_weight!r}")
        super().__init__()
        self.actor_network = actor_network
        self.class_weight = class_weight
        self.sample_weight = sample_weight
        self.reduction = reduction

    @property
    def in_keys(self) -> list[NestedKey]:
        # A live property, so set_keys(...) is always reflected: torchrl's own loss modules resolve keys the same way.
        weight = [self.tensor_keys.weight] if self.sample_weight else []
        return [*self.actor_network.in_keys, self.tensor_keys.label, *weight]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # no value estimator: labels are given

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        label = tensordict.get(self.tensor_keys.label).float()  # (..., 1)
        weight = torch.ones_like(label)
        if self.class_weight == "balanced":
            positives = label.sum().clamp(1.0, label.numel() - 1.0)
            weight = (
                torch.where(label > 0.5, 0.5 / positives, 0.5 / (label.numel() - positives)) * label.numel()
            )
        if self.sample_weight:
            weight = weight * tensordict.get(self.tensor_keys.weight).float()  # (..., 1)
        dist = self.actor_network.get_dist(tensordict)
        logits = dist.logits  # (..., 1)
        bce = binary_cross_entropy_with_logits(logits, label, reduction="none")
        loss_bce = self._reduce_loss(bce * weight, tensordict)
        keep = (logits > 0).float()
        return TensorDict(
            loss_bce=loss_bce,
            accuracy=(keep == label).float().mean().detach(),
            keep_rate=keep.mean().detach(),
        )
