# @package pretrain
# A very small agent on a few demonstrations, in seconds: tests the wiring, not the quality.
defaults:
  - default
  - _self_

steps: 12                             # AdamW steps
batch_size: 4                         # demonstrations per step
lr: 3.0e-3                            # peak learning rate
warmup_steps: 2                       # steps
time_limit_min: 0                     # min; no wall-clock limit
steps_per_chunk: 6                    # batches drawn together
report_window: 3                      # steps averaged for the first/last loss
checkpoint_every: 4                   # steps
val_every: 0                          # validate only at the end
val_episodes: 1                       # val episodes per subset
max_new_tokens: 12                    # tokens
horizons: [2, null]                   # context horizons
vocab_episodes: 4                     # episodes per subset for the vocabulary

model:
  vision_hidden_size: 16              # CLIP width
  vision_layers: 1                    # CLIP layers
  hidden_size: 32                     # Llama width
  layers: 2                           # Llama layers
  heads: 2                            # Llama attention heads
  kv_heads: 2                         # Llama key/value heads
  intermediate_size: 64               # Llama MLP width
