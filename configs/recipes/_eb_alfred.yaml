# @package _global_
# The EB-ALFRED half of an EB recipe (composed by configs/eb_alfred_<backbone>.yaml): the env and
# EmbodiedBench's own prompt for it.
# Needs EmbodiedBench + ai2thor 2.1.0 installed into this env and an X server on :1 (memctrl/envs/embodiedbench.py).
# The heads' training episodes are the ALFRED trajectories in EmbodiedBench's data/json_2.1.0 that no subset plays.
#
# Compute (estimates, not measured here):
# - simulator: AI2-THOR 2.1.0 (Unity) on X display :1, about 2 GB RAM and 1-2 CPU cores per env.
# - expert: GPT-4o at about 7-9 k input tokens (image 255 tokens) and 300-600 output tokens per call, about
#   US$0.025 per call at 2025 prices; EmbodiedBench-style open-loop plans need about 3-8 calls per episode, so
#   collecting 50 episodes x 5 subsets takes about 750-2000 calls.
defaults:
  - override /env: eb_alfred

backbone:
  prompt: eb_alfred                 # EmbodiedBench's own prompt text, with its 10 in-context examples
