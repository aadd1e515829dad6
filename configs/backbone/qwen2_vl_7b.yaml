# Qwen2-VL-7B-Instruct as the frozen agent M (EmbodiedBench's other Qwen baseline).
# python -m memctrl.train backbone=qwen2_vl_7b                       # hub download on first use
# python -m memctrl.train backbone=qwen2_vl_7b backbone.model=/models/Qwen2-VL-7B-Instruct       # offline
# Compute (estimate, not measured): 8.3 B params, 16.6 GB of bf16 weights; fits one 24 GB GPU.
defaults:
  - hf
  - _self_

model: Qwen/Qwen2-VL-7B-Instruct    # hub id, or a local directory holding config.json
dtype: bfloat16                     # weights and activations
device: cuda                        # cpu | cuda | cuda:N
attn_implementation: sdpa           # sdpa | eager | flash_attention_2 (needs the flash-attn package)
trust_remote_code: false            # the class ships with transformers
embedding_layer: -1                 # index into hidden_states (0 = input embeddings, -1 = last, normed)
pooling: last                       # last | mean, over the prompt up to the current image's last token
max_new_tokens: 1024                # tokens per response (EmbodiedBench allows 2048; a plan is 300-600)
image_size: 448                     # px, head_rgb resized to a square (448 px = 256 image tokens)
context_images: 0                   # images of the last k kept observations added to the prompt
prefix_cache: true                  # reuse the episode prefix's KV; each kept prefix costs its KV in GPU memory
