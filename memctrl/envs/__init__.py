"""Embodied environments: BabyAI-EB (``BabyAIEBEnv``, its five ``SUBSETS``), its privileged ``OracleExpert``, and
``MemoryControlEnv``, the memory-control MDP over any of them as a torchrl ``EnvBase``."""

from __future__ import annotations

from memctrl.envs.babyai_eb import SUBSETS, BabyAIEBEnv
from memctrl.envs.memory_env import MemoryControlEnv, paper_reward
from memctrl.envs.oracle import OracleExpert

__all__ = ["SUBSETS", "BabyAIEBEnv", "MemoryControlEnv", "OracleExpert", "paper_reward"]
