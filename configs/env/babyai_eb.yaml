# BabyAI-EB (memctrl/envs/babyai/): EmbodiedBench's contract over BabyAI worlds, on a CPU.
kind: babyai_eb
seed: 0                               # world seed
resolution: 224                       # px, head_rgb side (rendered only when the agent or expert reads images)
memory_rule: true                     # navigation needs the target in view or in context
loop: memctrl                         # when the agent plans. memctrl: at every env step | eb: as EmbodiedBench's
                                      # evaluator, a plan runs open loop until used up or an action fails
num_envs: 20                          # sub-episodes per MemoryControlEnv batch (online RL): 5 groups of the
                                      # default's online.group_size = 4 rollouts, one group per subset
