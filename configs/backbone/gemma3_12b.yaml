# Gemma-3-12B-IT as the frozen agent M (one of the paper's two backbones). The hub repo is gated: accept the
# licence on huggingface.co and `hf auth login` (or download it once and point backbone.model at the directory).
# python -m memctrl.train backbone=gemma3_12b                        # hub download on first use
# python -m memctrl.train backbone=gemma3_12b backbone.model=/models/gemma-3-12b-it             # offline
# Compute (estimate, not measured): 12.2 B params, 24.4 GB of bf16 weights; needs a 40 GB or larger GPU.
defaults:
  - hf                              # configs/backbone/hf.yaml: every key and its CPU default
  - _self_

# What differs from hf.yaml:
model: google/gemma-3-12b-it        # hub id, or a local directory holding config.json
dtype: bfloat16                     # Gemma-3 overflows in float16
device: cuda                        # cpu | cuda | cuda:N
attn_implementation: sdpa           # sdpa | eager (Gemma-3 has no flash-attention path in transformers)
max_new_tokens: 1024                # tokens per response (EmbodiedBench allows 2048; a plan is 300-600)
image_size: 896                     # px, head_rgb resized to a square (SigLIP's input: 896 px = 256 tokens)
