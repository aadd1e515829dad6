"""The memory head μ: a 3-layer MLP from the frozen backbone's embedding to one keep/discard logit.

μ is used through a torchrl ``ProbabilisticActor`` with a Bernoulli distribution: sampled while training
online (``ExplorationType.RANDOM``, the collectors' default), its mode ``p >= 0.5`` at evaluation
(``ExplorationType.DETERMINISTIC``, also what a bare actor call returns).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Binary
from torchrl.modules import ProbabilisticActor

from memctrl.checkpoint import CheckpointError, atomic_write_bytes, atomic_write_text

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"


@dataclass(frozen=True)
class MemoryHeadConfig:
    """Shape of μ. ``embedding_dim`` must equal the backbone's D."""

    embedding_dim: int
    hidden_dim: int = 256


class MemoryHead(nn.Module):
    """μ: ``(…, D)`` embedding → ``(…, 1)`` keep logit, through three linear layers.

    Args:
        embedding_dim: D, the backbone's embedding size.

    Keyword Args:
        hidden_dim: width of the two hidden layers.

    Examples:
        >>> head = MemoryHead(64, hidden_dim=32)
        >>> head(torch.zeros(5, 64)).shape
        torch.Size([5, 1])
    """

    def __init__(self, embedding_dim: int, *, hidden_dim: int = 256) -> None:
        super().__init__()
        self.config = MemoryHeadConfig(embedding_dim, hidden_dim)
        self.net = nn.Sequential(
            nn.Linear(embedding_dim, hidden_dim),
            nn.ReLU(),
            nn.Linear(hidden_dim, hidden_dim),
            nn.ReLU(),
            nn.Linear(hidden_dim, 1),
        )

    @property
    def embedding_dim(self) -> int:
        return self.config.embedding_dim

    def forward(self, embedding: torch.Tensor) -> torch.Tensor:
        return self.net(embedding)

    def check_backbone(self, embedding_dim: int) -> None:
        """Fail clearly when attached to a backbone whose embedding size is not this head's."""
        if embedding_dim != self.embedding_dim:
            raise ValueError(
                f"memory head expects {self.embedding_dim}-dim embeddings but the backbone gives "
                f"{embedding_dim}-dim ones; train a head on this backbone or load one trained on it"
            )

    def save_pretrained(self, directory: str | Path) -> Path:
        """Write ``config.json`` and ``model.safetensors`` under ``directory``, each atomically."""
        directory = Path(directory)
        state = {k: v.detach().contiguous() for k, v in self.state_dict().items()}
        atomic_write_bytes(directory / WEIGHTS_NAME, save(state))
        atomic_write_text(directory / CONFIG_NAME, json.dumps(asdict(self.config), indent=2))
        return directory

    @classmethod
    def from_pretrained(cls, directory: str | Path) -> MemoryHead:
        """Load a head written by ``save_pretrained`` (safetensors only: no pickle is read).

        A missing, truncated or garbled file raises ``CheckpointError`` naming it.
        """
        directory = Path(directory)
        missing = [n for n in (CONFIG_NAME, WEIGHTS_NAME) if not (directory / n).is_file()]
        if missing:
            raise CheckpointError(
                f"{directory} is not a saved memory head: missing {missing}; "
                f"expected {CONFIG_NAME} and {WEIGHTS_NAME} written by MemoryHead.save_pretrained"
            )
        try:
            config = MemoryHeadConfig(**json.loads((directory / CONFIG_NAME).read_text()))
            head = cls(config.embedding_dim, hidden_dim=config.hidden_dim)
            head.load_state_dict(load_file(str(directory / WEIGHTS_NAME)))
        except Exception as err:  # safetensors, json and torch each raise their own types for a bad file
            raise CheckpointError(
                f"memory head {directory} is corrupt or unreadable ({type(err).__name__}: {err})"
            ) from err
        return head


def make_memory_actor(head: MemoryHead, *, embedding_key: str = "embedding") -> ProbabilisticActor:
    """Wrap μ as a Bernoulli ``ProbabilisticActor`` writing ``action`` (b as float ``(…, 1)``),
    ``action_log_prob`` and ``logits``."""
    module = TensorDictModule(head, in_keys=[embedding_key], out_keys=["logits"])
    return ProbabilisticActor(
        module,
        in_keys=["logits"],
        out_keys=["action"],
        distribution_class=torch.distributions.Bernoulli,
        return_log_prob=True,
        spec=Binary(n=1, dtype=torch.float32),
    )


def fit_bce(
    loss_module: Any,
    optimizer: torch.optim.Optimizer,
    sample: Callable[[], Any],
    *,
    steps: range,
    name: str,
    on_step: Callable[[int, Any], None] | None = None,
    checkpoint: Path | None = None,
) -> None:
    """The one BCE fitting loop (offline heads, counterfactual heads): ``loss_module(sample())["loss_bce"]``
    minimised by ``optimizer`` for each step in ``steps``, then ``on_step(step, out)``. A non-finite loss stops it
    with ``FloatingPointError``, naming the last good ``checkpoint`` if there is one."""
    for step in steps:
        out = loss_module(sample())
        if not torch.isfinite(out["loss_bce"]):
            kept = f"the last good checkpoint is {checkpoint}" if checkpoint and checkpoint.is_file() else (
                "no checkpoint was written yet")  # fmt: skip
            raise FloatingPointError(f"non-finite loss ({out['loss_bce'].item()}) in stage {name} at step {step}; {kept}")
        optimizer.zero_grad()
        out["loss_bce"].backward()
        optimizer.step()
        if on_step is not None:
            on_step(step, out)
