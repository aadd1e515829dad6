# @package _global_
# The EB-Habitat half of an EB recipe (composed by configs/eb_habitat_<backbone>.yaml): the env and
# EmbodiedBench's own prompt for it.
# Needs EmbodiedBench + habitat-sim 0.3.0 / habitat-lab v0.3.0 installed into this env, the Habitat pickles
# (`git lfs pull`; train_validation.pickle is the heads' training split) and the scene assets downloaded into
# <EmbodiedBench>/embodiedbench/envs/eb_habitat/data, as EmbodiedBench's README says. No `data` link is needed in the
# working directory: the adapter runs habitat with envs/eb_habitat as its working directory
# (memctrl/envs/embodiedbench_setup.py).
#
# Compute (estimates, not measured here):
# - simulator: habitat-sim 0.3.0 rendering headless with EGL on the same GPU (about 1-2 GB of GPU memory),
#   about 3 GB RAM and 1-2 CPU cores per env; no X server.
# - expert: GPT-4o at about 4-6 k input tokens (image 255 tokens) and 300-600 output tokens per call, about
#   US$0.017 per call at 2025 prices; EmbodiedBench-style open-loop plans need about 3-8 calls per episode, so
#   collecting 50 episodes x 5 subsets takes about 750-2000 calls.
defaults:
  - override /env: eb_habitat

backbone:
  prompt: eb_habitat                 # EmbodiedBench's own prompt text, with its 10 in-context examples
