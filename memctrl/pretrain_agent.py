"""Train the agent MemCtrl trains itself: ``python -m memctrl.pretrain_agent output_dir=D`` saves it to ``D/agent``.

The stage itself is :func:`memctrl.agent.pretrain`; this is its Hydra entry point (``configs/pretrain_agent.yaml``,
the recipe in ``configs/pretrain/``). A finished ``D/agent`` is reused; a killed run resumes from its checkpoint.
Load the result with ``HFBackbone(model="D/agent", prompt="compact", image_size=56)``.
"""

from __future__ import annotations

from pathlib import Path

import hydra
from omegaconf import DictConfig

from memctrl.agent import pretrain


@hydra.main(version_base=None, config_path="../configs", config_name="pretrain_agent")
def main(cfg: DictConfig) -> None:
    pretrain(cfg.pretrain, Path(cfg.output_dir), seed=cfg.seed, progress=cfg.progress)


if __name__ == "__main__":
    main()
