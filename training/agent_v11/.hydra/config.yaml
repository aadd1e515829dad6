pretrain:
  steps: 1000000
  batch_size: 8
  lr: 3.0e-05
  min_lr: 3.0e-06
  warmup_steps: 100
  weight_decay: 0.01
  grad_clip: 1.0
  prompt_loss_weight: 1.0
  time_limit_min: 90
  torch_threads: 1
  steps_per_chunk: 100
  report_window: 50
  checkpoint_every: 200
  val_every: 10000
  val_episodes: 10
  prompt: lean
  describe_observation: true
  image_size: 56
  max_new_tokens: 24
  reasoning: true
  sighting: true
  horizons:
  - 4
  - 8
  - 8
  - null
  memory_policies:
  - complete
  - complete
  - random
  - rule
  - none
  random_rates:
  - 0.25
  - 0.5
  - 0.75
  action_noise: 0.1
  memory_goal_repeat: 1
  dagger_share: 0.5
  dagger_start: 0.0
  dagger_batch: 8
  vocab_episodes: 100
  init_from: memctrl/agent/shipped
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
seed: 12
output_dir: training/agent_v11
progress: false
