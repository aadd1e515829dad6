# MemCtrl, the CPU default: BabyAI-EB worlds, the planner stand-in as the frozen agent, and the paper's
# pipeline: expert collection -> offline BCE heads -> online REINFORCE head -> evaluation of every method.
# python -m memctrl.train                       (this file)
# python -m memctrl.train --config-name toy     (the whole pipeline in seconds)
# Swap parts with the config groups: backbone=planner|hf|qwen2_5_vl_7b|..., env=babyai_eb|eb_alfred|eb_habitat,
# expert=oracle|openai|hf.
defaults:
  - backbone: planner
  - env: babyai_eb
  - expert: oracle
  - rl: ${env}                        # REINFORCE's baseline and success weight per env (configs/rl/)
  - _self_

seed: 0
output_dir: outputs/default           # everything the run writes goes here
stage: all                            # all | expert | offline | online | eval
restart_stage: null                   # null | expert | offline | online | eval: discard that stage's files, redo it
progress: true                        # tqdm bars on long stages
torch_threads: 1                      # intra-op threads; 1 suits the planner's tiny tensors, null = torch's default
subsets: [base, common_sense, complex_instruction, spatial, long_horizon]

memory:
  horizon: 8                          # entries handed to the agent (the paper's token horizon h); null = unlimited

reward:
                                      # success_weight (the weight of r in R = r + 1[a valid]): configs/rl/
  valid_weight: 1.0                   # weight of 1[a valid]
  valid_offset: 1.0                   # dense term is 1[a valid] - offset: 0 valid, -1 invalid (0 = the paper's
                                      # literal +1 per valid step, which pays an episode for lasting longer)

offline:
  steps: 2400                         # Adam steps per head (chosen on val with 400 expert episodes per subset)
  batch_size: 256                     # samples per step, class-balanced
  lr: 1.0e-3                          # the paper's learning rate
  hidden_dim: 256                     # μ's hidden width

online:
  iterations: 30                      # collector batches (one Adam step each)
  episodes_per_batch: 128             # complete episodes per batch
  lr: 1.0e-4                          # fine-tuning μ_hindsight: at 1e-3 REINFORCE degrades it (docs/results.md)
  gamma: 0.95                         # discount of the Monte-Carlo return
                                      # baseline and group_size: configs/rl/ (by env)
  normalize_advantage: true
  entropy_coeff: 0.01
  grad_clip: 1.0                      # max grad norm
  init: head_hindsight                # scratch | head_paper | head_hindsight: REINFORCE fine-tunes that head
                                      # (from scratch it collapses; docs/results.md)
  algorithm: reinforce                # reinforce (head_rl) | counterfactual (head_cpi: counterfactual policy
                                      # iteration, counterfactual.rounds rounds; needs init=scratch)

counterfactual:                       # labels from replays with one keep decision flipped (docs/counterfactual.md)
  episodes_per_subset: 0              # branched train episodes per subset and round; 0 = off (no head_counterfactual)
  behaviour_rate: 0.4                 # keep probability of round 0's random behaviour gate
  branch: snapshot                    # snapshot (deepcopy the env every step) | replay (reset, cached prefix)
  stop_on_rejoin: true                # end a branch once it rejoins the factual run (the same Δ, fewer steps)
  zero_weight: 0.0                    # weight of a step whose Δ is 0 (label 0); |Δ| otherwise
  weighting: priority                 # priority (draws ∝ weight, plain BCE) | loss (uniform draws, weighted BCE)
  rounds: 3                           # policy iteration (online.algorithm=counterfactual): rounds, the first random
  round_eval_episodes: 0              # val episodes per subset scoring each round's head; 0 = off

collector:
  num_workers: 1                      # processes collecting online episodes (torchrl MultiSyncCollector when > 1)
  sync: true                          # MultiSyncCollector (true) or MultiAsyncCollector (false)
  backend: local                      # local | ray (torchrl's RayCollector; pip install -e '.[ray]')
  text_observation: false             # online batches also carry each observation's description (non-tensor);
                                      # nothing learns from it, and it costs ~1/4 of the pipeline's CPU time

eval:
  methods: auto                       # auto: every method this run's stages make (the controls, the rule gates, each
                                      # trained head and its random controls); a list is exactly what is evaluated
                                      # (memctrl/methods.py lists every method)
  episodes: 50                        # eval episodes per subset
  split: eval                         # eval | val (BabyAI-EB's held-out split, for choosing settings)
  num_envs: 10                        # sub-episodes per batch
  novelty_threshold: 0.9              # cosine similarity below which an observation counts as new
  horizons: []                        # extra horizons for the sweep (null = unlimited); [] = no sweep
  sweep_methods: null                 # the methods the sweep evaluates (a subset of eval.methods); null = all

checkpoint:
  expert_chunk: 20                    # episodes per atomically written expert chunk
  offline_every: 250                  # BCE steps between checkpoints
  online_every: 5                     # REINFORCE iterations between checkpoints

logger:
  backend: csv                        # csv | tensorboard | wandb | "" (off)
  project: memctrl

viz:                                  # python -m memctrl.visualize
  gate: head_rl                       # filmstrip method (any of memctrl/methods.py)
  subset: long_horizon                # eval subset of the filmstrip episode
  episode: 0                          # eval-split episode index
  max_frames: 30                      # frames drawn; longer episodes are cut

hydra:
  run:
    dir: ${output_dir}
  output_subdir: null
