# The agent recipe from scratch: the `agent` stage trains the agent (memctrl/agent, configs/pretrain/default.yaml,
# 18 min on one core) into <output_dir>/agent, then every stage of configs/agent.yaml runs on it.
# python -m memctrl.train --config-name agent_scratch output_dir=D
defaults:
  - agent
  - pretrain: default
  - _self_

output_dir: outputs/agent_scratch

backbone:
  model: null                         # null: the agent stage trains it into <output_dir>/agent
  prompt: ${pretrain.prompt}          # the prompt the agent is trained on
  describe_observation: ${pretrain.describe_observation}
  image_size: ${pretrain.image_size}  # px
  max_new_tokens: ${pretrain.max_new_tokens}  # tokens
