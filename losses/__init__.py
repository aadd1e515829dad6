"""Loss modules for the memory head μ: ``MemoryReinforceLoss`` (online) and ``MemoryBCELoss`` (offline)."""

from losses.bce import MemoryBCELoss
from losses.reinforce import MemoryReinforceLoss

__all__ = ["MemoryBCELoss", "MemoryReinforceLoss"]
