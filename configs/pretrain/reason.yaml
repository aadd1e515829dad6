# @package pretrain
# A third piece for the shipped agent: the second piece's recipe (configs/pretrain/continue.yaml: a warm restart
# from memctrl/agent/shipped on contexts shaped like evaluation's) with the reasoning step: each answer first
# states the teacher's current goal with its objects resolved, or "explore" (ContextPlanner.act_with_goal), as
# EmbodiedBench's answer reasons before its executable_plan. The spatial and long-horizon tasks, which the agent
# fails, are sequences of goals whose progress must be read off the memory.
# python -m memctrl.pretrain_agent pretrain=reason output_dir=D                (115 min on one core; resumes)
defaults:
  - continue
  - _self_

reasoning: true
max_new_tokens: 24                    # tokens; a reasoned answer is at most about 17
time_limit_min: 115                   # min of training wall clock (validation included)
