# MemCtrl on EB-Habitat with Qwen2.5-VL-7B-Instruct as the frozen agent and GPT-4o as the expert (the paper's run).
# python -m memctrl.train --config-name eb_habitat_qwen2_5_vl_7b
# Its heads train on episodes no eval subset holds; env.train_on_eval=true trains them on the eval episodes,
# as the paper did (docs/embodiedbench.md, "Result files, splits and subsets").
# Composed (defaults below) from the EB-Habitat half (_eb_habitat.yaml: env, prompt, what it needs, simulator
# and expert costs), what every EB recipe shares (_eb_common.yaml: expert, online, eval) and the backbone
# (configs/backbone/qwen2_5_vl_7b.yaml).
#
# Compute (estimates, not measured here):
# - agent: 8.3 B params in bf16 = 16.6 GB of weights; a prompt is about 3-5 k text tokens (EB's prompt with the
#   ~70 Habitat skills) + 256 image tokens (head_rgb resized to 448 px); KV cache about 57 kB/token,
#   under 1 GB. Peak about 20 GB: one 24 GB GPU (the paper used an A5000) or anything larger.
# - time: one agent call per env step (up to 30 steps + 10 invalid plans per episode), about 5-15 s per call with
#   HF generate on an A100/H100 -> 3-8 min per episode; 50 episodes x 5 subsets = 12-35 GPU-hours per evaluation
#   of one gate. The simulator adds about 0.1-0.5 s per step.
# - online RL (this recipe: 40 iterations x 32 episodes = 1280 episodes at 3-8 min each) is about 65-170
#   GPU-hours per head: lower online.iterations / online.episodes_per_batch to fit a budget.
defaults:
  - default
  - recipes/_eb_common
  - recipes/_eb_habitat
  - override backbone: qwen2_5_vl_7b  # configs/backbone/qwen2_5_vl_7b.yaml
  - _self_

output_dir: outputs/eb_habitat_qwen2_5_vl_7b
