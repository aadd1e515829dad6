backbone:
  kind: hf
  model: /work/wt_20/memctrl/agent/shipped
  dtype: float32
  device: cpu
  attn_implementation: null
  trust_remote_code: false
  embedding_layer: -1
  pooling: mean
  max_new_tokens: 24
  image_size: 56
  context_images: 0
  prompt: lean
  describe_observation: true
  embedding_span: observation
  prefix_cache: false
  json_schema: false
  important_rules: true
  image_first: false
env:
  kind: babyai_eb
  seed: 0
  resolution: 56
  memory_rule: true
  loop: memctrl
  num_envs: 8
expert:
  kind: oracle
  p_random: 0.5
  episodes_per_subset: 40
  labels:
  - paper
  - hindsight
online:
  baseline: mean
  group_size: 1
  iterations: 10
  episodes_per_batch: 32
  lr: 0.0001
  gamma: 0.95
  normalize_advantage: true
  entropy_coeff: 0.01
  grad_clip: 1.0
  init: head_hindsight
  algorithm: reinforce
reward:
  success_weight: 1.0
  valid_weight: 1.0
  valid_offset: 1.0
seed: 2
output_dir: /work/runs_p20/eval_table/h8_s2
stage: all
restart_stage: null
progress: false
torch_threads: 1
subsets:
- base
- common_sense
- complex_instruction
- spatial
- long_horizon
memory:
  horizon: 8
offline:
  steps: 600
  batch_size: 256
  lr: 0.001
  hidden_dim: 256
counterfactual:
  episodes_per_subset: 0
  behaviour_rate: 0.4
  branch: snapshot
  stop_on_rejoin: true
  zero_weight: 0.0
  weighting: priority
  rounds: 3
  round_eval_episodes: 0
collector:
  num_workers: 1
  sync: true
  backend: local
  text_observation: false
eval:
  methods:
  - none
  - complete
  - head_paper
  - head_rl
  - random_paper
  - random_rl
  - novelty
  - head_hindsight
  - random_hindsight
  - rule
  - random1_paper
  - random1_hindsight
  - random1_rl
  episodes: 20
  split: eval
  num_envs: 10
  novelty_threshold: 0.9
  horizons:
  - 4
  sweep_methods:
  - complete
  - rule
  - head_hindsight
checkpoint:
  expert_chunk: 20
  offline_every: 250
  online_every: 5
logger:
  backend: csv
  project: memctrl
viz:
  gate: head_rl
  subset: long_horizon
  episode: 0
  max_frames: 30
