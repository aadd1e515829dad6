# Train the agent MemCtrl trains itself into <output_dir>/agent/ (memctrl/agent, docs/agent.md).
# python -m memctrl.pretrain_agent output_dir=D                 (the default, at most 20 min on 2 CPU cores)
# python -m memctrl.pretrain_agent pretrain=toy output_dir=D    (a tiny agent in seconds, for smoke tests)
defaults:
  - pretrain: default
  - _self_

seed: 0
output_dir: outputs/agent             # the agent goes to <output_dir>/agent/, checkpoints to <output_dir>/pretrain/
progress: true                        # tqdm bar

hydra:
  run:
    dir: ${output_dir}                # the resolved config lands in <output_dir>/.hydra/ (memctrl.agent.shipped reads it)
