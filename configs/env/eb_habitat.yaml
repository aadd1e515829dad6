# EB-Habitat through EmbodiedBench's EBHabEnv (memctrl/envs/embodiedbench.py). Needs EmbodiedBench,
# habitat-sim 0.3.0 / habitat-lab v0.3.0 and the Habitat pickles (`git lfs pull`).
kind: eb_habitat
resolution: 500                       # px, head_rgb side (EmbodiedBench's v0 default)
memory_rule: false                    # EmbodiedBench has no memory rule
num_envs: 1                           # simulators per process: one habitat-sim instance (EmbodiedBench runs one)
