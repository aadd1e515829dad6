# MemCtrl on BabyAI-EB with the neural agent shipped in memctrl/agent/shipped/ (trained by MemCtrl itself, its
# provenance beside it; docs/agent.md): the paper's pipeline on its hidden states through HFBackbone, loaded like
# any checkpoint. No hand-written agent plays any episode, and no agent is trained.
# python -m memctrl.train --config-name agent output_dir=D
# python -m memctrl.train --config-name agent output_dir=D backbone.model=A    # another trained agent directory
# python -m memctrl.train --config-name agent_scratch output_dir=D             # train the agent first, then this
# python -m memctrl.train --config-name agent_toy output_dir=D                 # the wiring in seconds
defaults:
  - default
  - override backbone: hf
  - _self_

output_dir: outputs/agent

backbone:
  model: shipped                      # shipped: memctrl/agent/shipped; or a save_pretrained directory
  prompt: lean                        # the options the shipped agent was trained for (its pretrain.json; tested)
  describe_observation: true
  image_size: 56                      # px
  max_new_tokens: 24                  # tokens (its answer states a goal first: at most about 17)
  pooling: mean                       # μ reads the mean over the span: held out, the last token's state barely
                                      # carries the labels on this agent (benchmarks/head_probe.py, docs/agent.md)
  prefix_cache: false                 # the lean prompt's constant lead is ~9 of ~180 tokens a row: reuse ran
                                      # 0.99x as fast on this agent (2026-12-24, docs/performance.md)

env:
  resolution: ${backbone.image_size}  # px: render the views at the size the agent was trained on
  num_envs: 8
reward:
  success_weight: 1.0

# Sized to run end to end in about 30 min on 2 CPU cores with the shipped agent (docs/agent.md has the measured
# runs). The default's sizes (120 expert episodes per subset, 30 x 128 REINFORCE episodes, 50 eval episodes per
# subset) would take hours on a CPU with this agent: many of its episodes run to the invalid-action limit.
expert:
  episodes_per_subset: 40             # expert episodes per subset
offline:
  steps: 600                          # Adam steps per head (the planner default's 2,400 go with its 400 episodes)
online:
  baseline: mean                      # the agent's recipe as measured (the planner default's loo baseline, 4
  group_size: 1                       # rollouts and success weight 5 were chosen on the planner, not on it)
  iterations: 10                      # REINFORCE batches
  episodes_per_batch: 32              # episodes per batch

eval:
  episodes: 20                        # eval episodes per subset
  horizons: [4]                       # the horizon sweep (h = 8 is the main table's), over sweep_methods only:
                                      # h = 4, where gating has the most room (issue 25); with [2, 4, null] the
                                      # whole run took 37 min on the shared cores (2026-12-20, docs/agent.md)
  sweep_methods: [complete, rule, head_hindsight]   # none keeps nothing at any horizon
  methods: [none, complete, head_paper, head_rl, random_paper, random_rl, novelty, head_hindsight,
            random_hindsight, rule, random1_paper, random1_hindsight, random1_rl]
                                      # the default's list without simple: this agent was never taught to answer
                                      # the keep question, so simple keeps nothing (0.0% kept, docs/agent.md)
