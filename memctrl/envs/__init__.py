"""Embodied environments: BabyAI-EB (``BabyAIEBEnv``, its five ``SUBSETS``) and its privileged ``OracleExpert``."""

from __future__ import annotations

from memctrl.envs.babyai_eb import SUBSETS, BabyAIEBEnv
from memctrl.envs.oracle import OracleExpert

# ---- MemoryControlEnv (the lead's torchrl EnvBase) is exported here ----

__all__ = ["SUBSETS", "BabyAIEBEnv", "OracleExpert"]
