backbone:
  kind: hf
  model: /work/runs_p20/scratch/agent
  dtype: float32
  device: cpu
  attn_implementation: null
  trust_remote_code: false
  embedding_layer: -1
  pooling: mean
  max_new_tokens: 16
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
seed: 0
output_dir: /work/runs_p20/scratch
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
pretrain:
  steps: 8000
  batch_size: 8
  lr: 0.006
  min_lr: 0.0001
  warmup_steps: 100
  weight_decay: 0.01
  grad_clip: 1.0
  prompt_loss_weight: 1.0
  time_limit_min: 18
  torch_threads: 1
  steps_per_chunk: 25
  report_window: 50
  checkpoint_every: 100
  val_every: 2000
  val_episodes: 2
  prompt: lean
  describe_observation: true
  image_size: 56
  max_new_tokens: 16
  reasoning: false
  sighting: false
  horizons:
  - 2
  - 4
  - 8
  - null
  memory_policies:
  - complete
  - none
  - random
  - rule
  random_rates:
  - 0.25
  - 0.5
  - 0.75
  action_noise: 0.1
  memory_goal_repeat: 1
  dagger_share: 0.0
  dagger_start: 0.5
  dagger_batch: 8
  vocab_episodes: 100
  init_from: null
  model:
    patch_size: 8
    vision_hidden_size: 64
    vision_layers: 2
    vision_heads: 2
    hidden_size: 64
    layers: 2
    heads: 2
    kv_heads: 2
    intermediate_size: 256
    max_positions: 4096
