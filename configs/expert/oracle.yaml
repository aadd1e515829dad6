# BabyAI-EB's privileged oracle (memctrl/envs/babyai/oracle.py): solves every episode; failures are injected.
kind: oracle
p_random: 0.5                         # chance per expert step of a random skill (expert failures)
episodes_per_subset: 120              # train-split episodes rolled out per subset
labels: [paper, hindsight]            # label rules (memctrl/labels.py); the offline stage trains head_<rule>
