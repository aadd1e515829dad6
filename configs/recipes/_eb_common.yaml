# @package _global_
# What every EB recipe shares (composed by configs/eb_<env>_<backbone>.yaml): GPT-4o as the expert, the
# paper's online RL from scratch, and the evaluation of one EmbodiedBench subset on one simulator.
# A part, not a recipe: the recipes add the env half (_eb_alfred.yaml or _eb_habitat.yaml) and the backbone.
# Subsets: the paper's five (configs/default.yaml); `subsets=all` adds visual_appearance, EmbodiedBench's six.
defaults:
  - override /expert: openai          # GPT-4o (configs/expert/openai.yaml)

expert:
  max_requests: 3000                  # requests per run, retries included
  episodes_per_subset: 50             # train-split episodes rolled out per subset, as many as a subset holds

offline:
  steps: 600                          # Adam steps per head: the default's 2,400 were chosen for 400 BabyAI-EB
                                      # episodes per subset; 50 episodes are an eighth of that (not measured)

online:                               # baseline and success weight: configs/rl/<env>.yaml (the paper's reward)
  iterations: 40                      # collector batches
  episodes_per_batch: 32              # complete episodes per batch
  init: scratch                       # from scratch, as in the paper (hindsight labels need BabyAI-EB)

eval:
  methods: [none, complete, simple, head_paper, head_rl, random_paper, random_rl, novelty]
  episodes: 50                        # an EmbodiedBench subset
  num_envs: 1                         # one simulator
