# EB-Habitat through EmbodiedBench's EBHabEnv (memctrl/envs/embodiedbench.py). Needs EmbodiedBench,
# habitat-sim 0.3.0 / habitat-lab v0.3.0 and the Habitat pickles (`git lfs pull`).
kind: eb_habitat
resolution: 500                       # px, head_rgb side (EmbodiedBench's v0 default)
memory_rule: false                    # EmbodiedBench has no memory rule
train_on_eval: false                  # false: the heads train on episodes no eval subset holds | true: on the
                                      # eval episodes, the paper's protocol (results.md says which)
loop: memctrl                         # when the agent plans. memctrl: at every env step | eb: as EmbodiedBench's
                                      # evaluator, a plan runs open loop until used up or an action fails
num_envs: 1                           # simulators per process: one habitat-sim instance (EmbodiedBench runs one)
empty_plan: end                       # end: an empty plan ends the episode, as EmbodiedBench does | invalid:
                                      # an invalid action, and the episode goes on
step_retries: 2                       # retries of a simulator reset/step that raised, before the step fails
retry_delay_s: 30                     # s between retries
