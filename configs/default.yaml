# MemCtrl, the CPU default: BabyAI-EB worlds, the planner stand-in as the frozen agent, and the paper's
# pipeline: expert collection -> offline BCE head -> online REINFORCE head -> evaluation of every gate.
# python -m memctrl.train                       (this file)
# python -m memctrl.train --config-name toy     (the whole pipeline in seconds)
seed: 0
output_dir: outputs/default           # everything the run writes goes here
stage: all                            # all | expert | offline | online | eval
restart_stage: null                   # null | expert | offline | online | eval: discard that stage's files, redo it
progress: true                        # tqdm bars on long stages
torch_threads: 1                      # intra-op threads; 1 suits the planner's tiny tensors, null = torch's default
subsets: [base, common_sense, complex_instruction, spatial, long_horizon]

env:
  kind: babyai_eb                     # babyai_eb | eb_alfred | eb_habitat
  eval_set: base                      # default subset when one is needed
  split: train                        # split for training rollouts (evaluation always uses eval)
  seed: 0                             # BabyAI-EB world seed
  resolution: 224                     # px, head_rgb side
  render: false                       # the planner reads symbols, not pixels; hf backbones need true
  memory_rule: true                   # navigation needs the target in view or in context (BabyAI-EB)
  num_envs: 8                         # sub-episodes per MemoryControlEnv batch (online RL)

backbone:
  kind: planner                       # planner | hf
  embedding_dim: 336                  # D of the planner's frozen encoder (>= its 325 features)
  p_random_action: 0.1                # planner imperfection: chance per step of a random skill
  p_hallucinate: 0.1                  # planner imperfection: chance per step of navigating to an unseen object
  p_distract: 0.06                    # planner imperfection: added random-skill chance per context entry showing
                                      # nothing the instruction names (capped at 0.5): context length hurts
  embed_action: true                  # planner: the embedding also reads the proposed action (the entry μ gates)
  seed: 0
  # hf only (see configs/recipes/): a hub id or a local directory, and how to run it
  model: null
  dtype: float32                      # float32 | bfloat16 | float16
  device: cpu
  attn_implementation: null           # null: sdpa_unpadded on cpu, else the model default | sdpa | eager | flash_attention_2
  trust_remote_code: false
  embedding_layer: -1                 # hidden-state layer pooled for μ
  pooling: last                       # last | mean
  max_new_tokens: 256                 # tokens
  image_size: 224                     # px, observations are resized to this before the processor
  context_images: 0                   # images of the last k kept observations added to the prompt

memory:
  horizon: 8                          # entries handed to the agent (the paper's token horizon h); null = unlimited

reward:
  success_weight: 1.0                 # weight of r (task success) in R = r + 1[a valid]
  valid_weight: 1.0                   # weight of 1[a valid]
  valid_offset: 1.0                   # dense term is 1[a valid] - offset: 0 valid, -1 invalid (0 = the paper's
                                      # literal +1 per valid step, which pays an episode for lasting longer)

expert:
  kind: oracle                        # oracle | openai | hf
  p_random: 0.5                       # chance per expert step of a random skill (expert failures)
  episodes_per_subset: 120            # train-split episodes rolled out per subset
  labels: paper                       # paper | hindsight: the rule head_offline is trained on
  # openai / hf only
  base_url: null
  model: null
  api_key_env: OPENAI_API_KEY         # name of the environment variable holding the key (never the key)
  max_requests: 1000                  # request budget per run
  timeout_s: 60                       # s per request
  cache_dir: null                     # null = <output_dir>/expert/cache

offline:
  steps: 600                          # Adam steps
  batch_size: 256                     # samples per step, class-balanced
  lr: 1.0e-3                          # the paper's learning rate
  hidden_dim: 256                     # μ's hidden width
  compare_labels: true                # also train head_hindsight on the other label rule and evaluate it

online:
  iterations: 30                      # collector batches (one Adam step each)
  episodes_per_batch: 128             # complete episodes per batch
  lr: 1.0e-4                          # fine-tuning μ_hindsight: at 1e-3 REINFORCE degrades it (README)
  gamma: 0.95                         # discount of the Monte-Carlo return
  baseline: mean                      # mean (batch mean) | value (a critic V(e) fitted to the returns) | none
                                      # | loo (leave-one-out over the group_size rollouts of each episode)
  group_size: 1                       # rollouts per training episode (loo needs >= 2; divides env.num_envs)
  normalize_advantage: true
  entropy_coeff: 0.01
  grad_clip: 1.0                      # max grad norm
  init: hindsight                     # scratch | offline (head_offline) | paper | hindsight (that rule's head):
                                      # REINFORCE fine-tunes μ_hindsight (from scratch it collapses; README)

collector:
  num_workers: 1                      # processes collecting online episodes (torchrl MultiSyncCollector when > 1)
  sync: true                          # MultiSyncCollector (true) or MultiAsyncCollector (false)
  backend: local                      # local | ray (torchrl's RayCollector; pip install -e '.[ray]')
  text_observation: false             # online batches also carry each observation's description (non-tensor);
                                      # nothing learns from it, and it costs ~1/4 of the pipeline's CPU time

eval:
  methods: [none, complete, simple, head_offline, head_rl, random_offline, random_rl, novelty]
  episodes: 50                        # eval episodes per subset
  split: eval                         # eval | val (BabyAI-EB's held-out split, for choosing settings)
  num_envs: 10                        # sub-episodes per batch
  novelty_threshold: 0.9              # cosine similarity below which an observation counts as new
  horizons: []                        # extra horizons for the sweep (null = unlimited); [] = no sweep

checkpoint:
  expert_chunk: 20                    # episodes per atomically written expert chunk
  offline_every: 250                  # BCE steps between checkpoints
  online_every: 5                     # REINFORCE iterations between checkpoints

logger:
  backend: csv                        # csv | tensorboard | wandb | "" (off)
  project: memctrl

viz:                                  # python -m memctrl.visualize
  gate: head_rl                       # filmstrip gate (any eval method) | "" (no filmstrip)
  subset: long_horizon                # eval subset of the filmstrip episode
  episode: 0                          # eval-split episode index
  max_frames: 30                      # frames drawn; longer episodes are cut

hydra:
  run:
    dir: ${output_dir}
  output_subdir: null
