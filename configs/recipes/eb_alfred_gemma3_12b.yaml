# @package _global_
# MemCtrl on EB-ALFRED with Gemma-3-12B-IT as the frozen agent and GPT-4o as the expert (the paper's run).
# python -m memctrl.train +recipes=eb_alfred_gemma3_12b
# Needs EmbodiedBench + ai2thor 2.1.0 installed into this env and an X server on :1 (memctrl/envs/embodiedbench.py).
#
# Compute (estimates, not measured here):
# - agent: 12.2 B params in bf16 = 24.4 GB of weights; a prompt is about 5-8 k text tokens + 256 image
#   tokens (SigLIP at 896 px); KV cache up to about 3 GB (48 layers, 5 of 6 with a 1 k-token window). Peak
#   about 28-30 GB: one 40 GB+ GPU (A100 40 GB, L40S, H100). It does not fit a 24 GB card in bf16 (the paper's
#   A5000 run must have quantized it: 8-bit weights are about 13 GB).
# - time: one agent call per env step (up to 30 steps + 10 invalid plans per episode), about 8-20 s per call with
#   HF generate on an A100/H100 -> 4-10 min per episode; 50 episodes x 5 subsets = 17-45 GPU-hours per evaluation
#   of one gate. The simulator adds about 0.3-1 s per step.
# - simulator: AI2-THOR 2.1.0 (Unity) on X display :1, about 2 GB RAM and 1-2 CPU cores per env.
# - expert: GPT-4o at about 7-9 k input tokens (image 255 tokens) and 300-600 output tokens per call, about
#   US$0.025 per call at 2025 prices; EmbodiedBench-style open-loop plans need about 3-8 calls per episode, so
#   collecting 50 episodes x 5 subsets takes about 750-2000 calls.
# - online RL (this recipe: 40 iterations x 32 episodes = 1280 episodes at 4-10 min each) is about 85-210
#   GPU-hours per head: lower online.iterations / online.episodes_per_batch to fit a budget.
defaults:
  - override /backbone: gemma3_12b          # configs/backbone/gemma3_12b.yaml
  - override /env: eb_alfred
  - override /expert: openai          # GPT-4o (configs/expert/openai.yaml)

backbone:
  prompt: eb_alfred                 # EmbodiedBench's own prompt text, with its 10 in-context examples

output_dir: outputs/eb_alfred_gemma3_12b

expert:
  max_requests: 3000                  # requests per run, retries included
  episodes_per_subset: 50             # every episode of an EmbodiedBench subset

online:
  iterations: 40                      # collector batches
  episodes_per_batch: 32              # complete episodes per batch
  init: scratch                       # from scratch, as in the paper (hindsight labels need BabyAI-EB)

eval:
  methods: [none, complete, simple, head_paper, head_rl, random_paper, random_rl, novelty]
  episodes: 50                        # an EmbodiedBench subset
  num_envs: 1                         # one simulator
