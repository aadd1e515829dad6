# MemCtrl on EB-ALFRED with Gemma-3-12B-IT as the frozen agent and GPT-4o as the expert (the paper's run).
# python -m memctrl.train --config-name eb_alfred_gemma3_12b
# Its heads train on episodes no eval subset holds; env.train_on_eval=true trains them on the eval episodes,
# as the paper did (docs/embodiedbench.md, "Result files, splits and subsets").
# Composed (defaults below) from the EB-ALFRED half (_eb_alfred.yaml: env, prompt, what it needs, simulator
# and expert costs), what every EB recipe shares (_eb_common.yaml: expert, online, eval) and the backbone
# (configs/backbone/gemma3_12b.yaml).
#
# Compute (estimates, not measured here):
# - agent: 12.2 B params in bf16 = 24.4 GB of weights; a prompt is about 5-8 k text tokens + 256 image
#   tokens (SigLIP at 896 px); KV cache up to about 3 GB (48 layers, 5 of 6 with a 1 k-token window). Peak
#   about 28-30 GB: one 40 GB+ GPU (A100 40 GB, L40S, H100). It does not fit a 24 GB card in bf16 (the paper's
#   A5000 run must have quantized it: 8-bit weights are about 13 GB).
# - time: one agent call per env step (up to 30 steps + 10 invalid plans per episode), about 8-20 s per call with
#   HF generate on an A100/H100 -> 4-10 min per episode; 50 episodes x 5 subsets = 17-45 GPU-hours per evaluation
#   of one gate. The simulator adds about 0.3-1 s per step.
# - online RL (this recipe: 40 iterations x 32 episodes = 1280 episodes at 4-10 min each) is about 85-210
#   GPU-hours per head: lower online.iterations / online.episodes_per_batch to fit a budget.
defaults:
  - default
  - recipes/_eb_common
  - recipes/_eb_alfred
  - override backbone: gemma3_12b  # configs/backbone/gemma3_12b.yaml
  - _self_

output_dir: outputs/eb_alfred_gemma3_12b
