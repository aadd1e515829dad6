# @package pretrain
# configs/pretrain/reason.yaml with a pointer into the memory: each reasoned answer also says at which step the
# goal's object was last seen (the current step when it is in view, else the memory entry that shows it), so
# that where the goal is read from is supervised, not only what it is. The shipped agents state a goal whose
# object only their memory shows 23% of the time (docs/agent.md, "goal recall"). Every word it adds ("seen",
# "at", "step", the numbers) is in the shipped agent's vocabulary.
# python -m memctrl.pretrain_agent pretrain=sighting output_dir=D              (resumes)
defaults:
  - reason
  - _self_

sighting: true                        # the answer is at most 21 tokens (train episodes, the shipped vocabulary):
                                      # reason's max_new_tokens of 24 holds it
