# A larger local Hugging Face MLLM as the expert (memctrl/experts/hf.py). Set expert.backbone.model.
defaults:
  - /backbone@backbone: hf
  - _self_

kind: hf
p_random: 0.0                         # no injected random skills: the model fails on its own
episodes_per_subset: 50               # episodes rolled out per subset
labels: [paper]                       # label rules; hindsight needs BabyAI-EB's object facts
