"""Train the agent MemCtrl trains itself: ``python -m memctrl.pretrain_agent output_dir=D`` saves it to ``D/agent``.

The stage itself is :func:`memctrl.agent.pretrain`; this is its Hydra entry point (``configs/pretrain_agent.yaml``,
the recipe in ``configs/pretrain/``). A finished ``D/agent`` is reused; a killed run resumes from its checkpoint.
Load the result with ``HFBackbone(model="D/agent", **agent_backbone_kwargs(cfg.pretrain))`` (its ``pretrain.json``
records those options).
"""

from __future__ import annotations

from pathlib import Path

import hydra
from omegaconf import DictConfig

from memctrl.agent import pretrain
from memctrl.errors import run_cli


def _pretrain(cfg: DictConfig) -> Path:
    return pretrain(cfg.pretrain, Path(cfg.output_dir), seed=cfg.seed, progress=cfg.progress)


@hydra.main(version_base=None, config_path="../configs", config_name="pretrain_agent")
def main(cfg: DictConfig) -> None:
    # A user's error (other settings than the run's, a bad value) is printed as one line, exit status 2.
    run_cli(_pretrain, cfg)


if __name__ == "__main__":
    main()
