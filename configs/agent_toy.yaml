# The agent recipe in about a minute, for CI: a very small agent on a few demonstrations, through the real
# save/load path, then every stage. It tests the wiring, not the quality.
defaults:
  - agent_scratch
  - override pretrain: toy
  - _self_

output_dir: outputs/agent_toy
progress: false
env:
  num_envs: 2
expert:
  episodes_per_subset: 2
offline:
  steps: 20
  batch_size: 32
  hidden_dim: 32
online:
  iterations: 1
  episodes_per_batch: 2
eval:
  episodes: 1
  num_envs: 1
  horizons: []
  methods: [none, complete, rule, head_paper, head_hindsight, head_rl, random1_hindsight]
