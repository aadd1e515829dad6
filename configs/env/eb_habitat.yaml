# EB-Habitat through EmbodiedBench's EBHabEnv (memctrl/envs/embodiedbench.py). Needs EmbodiedBench,
# habitat-sim 0.3.0 / habitat-lab v0.3.0 and the Habitat pickles (`git lfs pull`).
kind: eb_habitat
resolution: 500                       # px, head_rgb side (EmbodiedBench's v0 default)
memory_rule: false                    # EmbodiedBench has no memory rule
num_envs: 1                           # simulators per process: one habitat-sim instance (EmbodiedBench runs one)
empty_plan: end                       # end: an empty plan ends the episode, as EmbodiedBench does | invalid:
                                      # an invalid action, and the episode goes on
step_retries: 2                       # retries of a simulator reset/step that raised, before the step fails
retry_delay_s: 30                     # s between retries
