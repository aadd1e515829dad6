# Counterfactual policy iteration (docs/counterfactual.md): the counterfactual recipe with the online stage
# training head_cpi from scratch (collect under the current head, refit, counterfactual.rounds rounds; round 0
# is the counterfactual stage's) instead of head_rl by REINFORCE.
# python -m memctrl.train --config-name counterfactual_pi output_dir=runs/counterfactual_pi
defaults:
  - counterfactual
  - _self_

output_dir: outputs/counterfactual_pi
online:
  init: scratch                       # policy iteration starts from scratch
  algorithm: counterfactual           # head_cpi instead of head_rl
counterfactual:
  rounds: 3                           # rounds of policy iteration, round 0 under the random gate
  round_eval_episodes: 20             # val episodes per subset scoring each round's head
eval:
  methods: [none, complete, novelty, rule, head_hindsight, head_counterfactual, head_cpi, random_hindsight,
            random_counterfactual, random_cpi, random1_hindsight, random1_counterfactual, random1_cpi]
