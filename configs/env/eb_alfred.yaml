# EB-ALFRED through EmbodiedBench's EBAlfEnv (memctrl/envs/embodiedbench.py). Needs EmbodiedBench, ai2thor 2.1.0
# and an X server on :1.
kind: eb_alfred
resolution: 500                       # px, head_rgb side (EmbodiedBench's v0 default)
memory_rule: false                    # EmbodiedBench has no memory rule
num_envs: 1                           # simulators per process: one AI2-THOR instance (EmbodiedBench runs one)
