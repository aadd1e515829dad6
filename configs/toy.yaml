# The whole pipeline in seconds, for smoke tests: tiny expert buffer, few steps, few eval episodes.
defaults:
  - default
  - _self_

output_dir: outputs/toy
progress: false
env:
  num_envs: 4
expert:
  episodes_per_subset: 6
offline:
  steps: 30
  batch_size: 64
  hidden_dim: 32
online:
  iterations: 2
  episodes_per_batch: 4
eval:
  episodes: 4
  num_envs: 4
