# @package _global_
# REINFORCE's baseline and reward on EB-Habitat (chosen by env: configs/default.yaml's `rl: ${env}`): one
# simulator, so no groups of rollouts, and the paper's reward R = r + 1[a valid].
online:
  baseline: mean                      # mean | value | none | loo (loo needs group_size rollouts on group_size envs)
  group_size: 1
reward:
  success_weight: 1.0
