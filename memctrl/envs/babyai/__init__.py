"""BabyAI-EB, the CPU benchmark, in one package: the env (``BabyAIEBEnv``, its five ``SUBSETS``), its worlds,
tasks and skills, the privileged ``OracleExpert``, and the rule-based planner that stands in for an MLLM on a CPU
(``PlannerBackbone``, with its hand-written ``ObservationEncoder``)."""

from __future__ import annotations

from memctrl.envs.babyai.env import EVAL_EPISODES, SUBSETS, BabyAIEBEnv
from memctrl.envs.babyai.oracle import OracleExpert

__all__ = ["EVAL_EPISODES", "SUBSETS", "BabyAIEBEnv", "OracleExpert"]
