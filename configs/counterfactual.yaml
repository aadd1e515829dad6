# The CPU default plus counterfactual labels (docs/counterfactual.md): the counterfactual stage fits
# head_counterfactual on branched episodes of a random gate, evaluated next to every head of the default.
# python -m memctrl.train --config-name counterfactual output_dir=runs/counterfactual
# (--config-name counterfactual_pi: counterfactual policy iteration in the online stage instead of REINFORCE)
defaults:
  - default
  - _self_

output_dir: outputs/counterfactual
expert:
  episodes_per_subset: 120            # the expert buffer this recipe was chosen and measured with
offline:                              # (docs/counterfactual.md), not the default's larger one
  steps: 600
online:                               # and its REINFORCE settings (the default's before 2026-12-24)
  baseline: mean
  group_size: 1
env:
  num_envs: 8
reward:                               # the return Δ counts: R = r + 1[a valid] - 1
  success_weight: 1.0
counterfactual:                       # chosen on the val split (docs/counterfactual.md)
  episodes_per_subset: 200            # branched train episodes per subset
  weighting: priority                 # draws ∝ |Δ| (PrioritizedSampler), plain BCE: the val choice (cf_selection.py)
eval:
  methods: [none, complete, novelty, rule, head_paper, head_hindsight, head_rl, head_counterfactual,
            random_hindsight, random_rl, random_counterfactual, random1_hindsight, random1_rl,
            random1_counterfactual]
