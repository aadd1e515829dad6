# @package pretrain
# The recipe of the agent shipped in memctrl/agent/shipped/ (its PROVENANCE.json records the run): the default
# recipe given 135 minutes of one CPU core instead of 18. The clock ends it (steps is only a ceiling), and the
# cosine decay spans the 135 minutes. It resumes from <output_dir>/pretrain/checkpoint.pt when killed.
# python -m memctrl.pretrain_agent pretrain=shipped output_dir=D
defaults:
  - default
  - _self_

steps: 1000000                        # a ceiling; time_limit_min ends the run first
time_limit_min: 135                   # min of training wall clock (validation included)
checkpoint_every: 200                 # steps between crash-safe checkpoints
val_every: 10000                      # steps between val runs: the learning curve in pretrain.json
val_episodes: 10                      # val episodes per subset (complete memory, h = 8)
