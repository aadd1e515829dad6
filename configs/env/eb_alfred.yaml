# EB-ALFRED through EmbodiedBench's EBAlfEnv (memctrl/envs/embodiedbench.py). Needs EmbodiedBench, ai2thor 2.1.0
# and an X server on :1.
kind: eb_alfred
resolution: 500                       # px, head_rgb side (EmbodiedBench's v0 default)
memory_rule: false                    # EmbodiedBench has no memory rule
num_envs: 1                           # simulators per process: one AI2-THOR instance (EmbodiedBench runs one)
empty_plan: end                       # end: an empty plan ends the episode, as EmbodiedBench does | invalid:
                                      # an invalid action, and the episode goes on
step_retries: 2                       # retries of a simulator reset/step that raised, before the step fails
retry_delay_s: 30                     # s between retries
