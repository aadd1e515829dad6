# BabyAI-EB's privileged oracle (memctrl/envs/babyai/oracle.py): solves every episode; failures are injected.
kind: oracle
p_random: 0.5                         # chance per expert step of a random skill (expert failures)
episodes_per_subset: 400              # train-split episodes rolled out per subset (chosen on val over 3 seeds,
                                      # against 120: docs/results.md, "How the defaults were chosen")
labels: [paper, hindsight]            # label rules (memctrl/labels.py); the offline stage trains head_<rule>
