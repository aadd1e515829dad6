# @package pretrain
# A further piece of training for the shipped agent: a warm restart from memctrl/agent/shipped (its vocabulary and
# weights, a new optimizer and schedule) on contexts shaped like evaluation's. The shipped recipe's rows hold
# about 2 memory entries (horizons 2-unlimited, a quarter of the episodes with no memory); the method table plays
# h = 4 and h = 8 with 6-8 entries, where the shipped agent agrees with the teacher 54.5% against 61.1% at h = 2
# (val, 10 episodes per subset). So here h = 2 is dropped and complete memory is drawn twice as often.
# python -m memctrl.pretrain_agent pretrain=continue output_dir=D            (135 min on one core; resumes)
defaults:
  - shipped
  - _self_

init_from: memctrl/agent/shipped       # relative to the working directory (run from the repository root)
lr: 3.0e-3                            # half the first piece's peak: a warm restart, not a new start
horizons: [4, 8, 8, null]
memory_policies: [complete, complete, random, rule, none]
