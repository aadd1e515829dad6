# @package _global_
# REINFORCE's baseline and reward on BabyAI-EB (chosen by env: configs/default.yaml's `rl: ${env}`): the val choice
# over 3 seeds on the default expert buffer (docs/results.md, "How the defaults were chosen").
online:
  baseline: loo                       # mean (batch mean) | value (a critic V(e) fitted to the returns) | none
                                      # | loo (leave-one-out over the group_size rollouts of each episode)
  group_size: 4                       # rollouts per training episode (loo needs >= 2; divides env.num_envs)
reward:
  success_weight: 5.0                 # weight of r (task success) in R = r + 1[a valid]; 1 is the paper's
