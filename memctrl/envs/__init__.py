"""Embodied environments (BabyAI-EB in ``memctrl.envs.babyai``, EmbodiedBench's adapters in
``memctrl.envs.embodiedbench``) and ``MemoryControlEnv``, the memory-control MDP over any of them as a torchrl
``EnvBase``."""

from __future__ import annotations

from memctrl.envs.memory_env import MemoryControlEnv, paper_reward

__all__ = ["MemoryControlEnv", "paper_reward"]
