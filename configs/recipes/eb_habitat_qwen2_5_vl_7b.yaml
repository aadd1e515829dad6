# @package _global_
# MemCtrl on EB-Habitat with Qwen2.5-VL-7B-Instruct as the frozen agent and GPT-4o as the expert (the paper's run).
# python -m memctrl.train +recipes=eb_habitat_qwen2_5_vl_7b
# Needs EmbodiedBench + habitat-sim 0.3.0 / habitat-lab v0.3.0 installed into this env, the Habitat pickles
# (`git lfs pull`) and `data -> <EmbodiedBench>/embodiedbench/envs/eb_habitat/data` in the working directory.
#
# Compute (estimates, not measured here):
# - agent: 8.3 B params in bf16 = 16.6 GB of weights; a prompt is about 3-5 k text tokens (EB's prompt with the
#   ~70 Habitat skills) + 256 image tokens (head_rgb resized to 448 px); KV cache about 57 kB/token,
#   under 1 GB. Peak about 20 GB: one 24 GB GPU (the paper used an A5000) or anything larger.
# - time: one agent call per env step (up to 30 steps + 10 invalid plans per episode), about 5-15 s per call with
#   HF generate on an A100/H100 -> 3-8 min per episode; 50 episodes x 5 subsets = 12-35 GPU-hours per evaluation
#   of one gate. The simulator adds about 0.1-0.5 s per step.
# - simulator: habitat-sim 0.3.0 rendering headless with EGL on the same GPU (about 1-2 GB of GPU memory),
#   about 3 GB RAM and 1-2 CPU cores per env; no X server.
# - expert: GPT-4o at about 4-6 k input tokens (image 255 tokens) and 300-600 output tokens per call, about
#   US$0.017 per call at 2025 prices; EmbodiedBench-style open-loop plans need about 3-8 calls per episode, so
#   collecting 50 episodes x 5 subsets takes about 750-2000 calls.
# - online RL (this recipe: 40 iterations x 32 episodes = 1280 episodes at 3-8 min each) is about 65-170
#   GPU-hours per head: lower online.iterations / online.episodes_per_batch to fit a budget.
defaults:
  - override /backbone: qwen2_5_vl_7b          # configs/backbone/qwen2_5_vl_7b.yaml
  - override /env: eb_habitat
  - override /expert: openai          # GPT-4o (configs/expert/openai.yaml)

backbone:
  prompt: eb_habitat                 # EmbodiedBench's own prompt text, with its 10 in-context examples

output_dir: outputs/eb_habitat_qwen2_5_vl_7b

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
