# Qwen2-VL-7B-Instruct as the frozen agent M (EmbodiedBench's other Qwen baseline).
# python -m memctrl.train backbone=qwen2_vl_7b                       # hub download on first use
# python -m memctrl.train backbone=qwen2_vl_7b backbone.model=/models/Qwen2-VL-7B-Instruct       # offline
# Compute (estimate, not measured): 8.3 B params, 16.6 GB of bf16 weights; fits one 24 GB GPU.
defaults:
  - hf                              # configs/backbone/hf.yaml: every key and its CPU default
  - _self_

# What differs from hf.yaml:
model: Qwen/Qwen2-VL-7B-Instruct    # hub id, or a local directory holding config.json
dtype: bfloat16                     # weights and activations
device: cuda                        # cpu | cuda | cuda:N
attn_implementation: sdpa           # sdpa | eager | flash_attention_2 (needs the flash-attn package)
max_new_tokens: 1024                # tokens per response (EmbodiedBench allows 2048; a plan is 300-600)
image_size: 448                     # px, head_rgb resized to a square (448 px = 256 image tokens)
