# The whole pipeline in seconds, for smoke tests: tiny expert buffer, few steps, few eval episodes.
defaults:
  - default
  - _self_

output_dir: outputs/toy
progress: false
env:
  num_envs: 4
reward:
  success_weight: 1.0
expert:
  episodes_per_subset: 6
offline:
  steps: 30
  batch_size: 64
  hidden_dim: 32
online:
  baseline: mean                      # the default's loo baseline needs 4 rollouts x 5 subsets = 20 envs
  group_size: 1
  iterations: 2
  episodes_per_batch: 4
eval:
  episodes: 4
  num_envs: 4
