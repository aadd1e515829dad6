# The CPU stand-in for an MLLM (memctrl/envs/babyai/planner.py): a rule-based planner over BabyAI-EB's symbols
# with a frozen hand-written encoder. BabyAI-EB only.
kind: planner
embedding_dim: 336                    # D of the planner's frozen encoder (>= its 325 features)
p_random_action: 0.1                  # chance per step of a random skill
p_hallucinate: 0.1                    # chance per step of navigating to an unseen object
p_distract: 0.06                      # added random-skill chance per context entry showing nothing the
                                      # instruction names (capped at 0.5): context length hurts
embed_action: true                    # the embedding also reads the proposed action (the entry μ gates)
seed: 0
