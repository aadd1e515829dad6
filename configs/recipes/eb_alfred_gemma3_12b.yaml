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
# - online RL (default.yaml: 40 iterations x 32 episodes = 1280 episodes at 4-10 min each) is about 85-210
#   GPU-hours per head: lower online.iterations / online.episodes_per_batch to fit a budget.
defaults:
  - gemma3_12b                      # the backbone: block (configs/recipes/gemma3_12b.yaml)
  - _self_

output_dir: outputs/eb_alfred_gemma3_12b

env:
  kind: eb_alfred
  eval_set: base                      # default subset; `subsets` (default.yaml) lists the paper's five
  split: train                        # EmbodiedBench has no training split: train and eval play the same episodes
  resolution: 500                     # px, head_rgb side (EmbodiedBench's v0 default)
  render: true                        # (BabyAI-EB only) EmbodiedBench always renders
  memory_rule: false                  # EmbodiedBench has no memory rule
  num_envs: 1                         # simulators per process: one AI2-THOR instance (EmbodiedBench runs one)

# A local expert instead of GPT-4o: expert.kind=hf with an expert.backbone block shaped like a backbone recipe
# (e.g. model: Qwen/Qwen2.5-VL-72B-Instruct, about 145 GB in bf16), see memctrl/experts/hf.py.
expert:
  kind: openai
  base_url: https://api.openai.com/v1
  model: gpt-4o-2024-08-06            # GPT-4o, pinned: 56.3% EB-ALFRED success in EmbodiedBench
  api_key_env: OPENAI_API_KEY         # name of the environment variable holding the key (never the key)
  max_requests: 3000                  # HTTP requests per run, retries included (~US$75 at most)
  timeout_s: 120                      # s per request
  max_retries: 5                      # retries after 429 / 5xx / timeout
  retry_base_delay_s: 2.0             # s, doubles per retry
  cache_dir: null                     # null = <output_dir>/expert/cache; reruns of cached calls cost nothing
  episodes_per_subset: 50             # every episode of an EmbodiedBench subset
  p_random: 0.0                       # no injected random skills: GPT-4o fails on its own (and its history
                                      # would not show a replaced action)

eval:
  episodes: 50                        # an EmbodiedBench subset
  num_envs: 1                         # one simulator
