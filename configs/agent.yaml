# MemCtrl on BabyAI-EB with the neural agent it trains itself (memctrl/agent, docs/agent.md): a tiny LLaVA trained
# by behaviour cloning first (the `agent` stage, into <output_dir>/agent), then the paper's pipeline on its hidden
# states through HFBackbone, loaded like any checkpoint. No hand-written agent plays any episode.
# python -m memctrl.train --config-name agent output_dir=D
# python -m memctrl.train --config-name agent output_dir=D2 backbone.model=D/agent   # reuse a trained agent
# python -m memctrl.train --config-name agent_toy output_dir=D                       # the wiring in seconds
defaults:
  - default
  - pretrain: default
  - override backbone: hf
  - _self_

output_dir: outputs/agent

backbone:
  model: null                         # null: the agent stage trains it into <output_dir>/agent
  prompt: ${pretrain.prompt}          # the prompt the agent was trained on (compact)
  describe_observation: ${pretrain.describe_observation}
  image_size: ${pretrain.image_size}  # px
  max_new_tokens: ${pretrain.max_new_tokens}  # tokens
  prefix_cache: false                 # the compact prompt's constant lead is ~30 of ~360 tokens: reuse ran
                                      # 0.87-0.95x as fast on this agent (docs/performance.md)

env:
  resolution: ${pretrain.image_size}  # px: render the views at the size the agent was trained on

eval:
  horizons: [2, 4, 8, null]           # the horizon sweep: where complete memory's extra context hurts, and where not
