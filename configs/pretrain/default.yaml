# @package pretrain
# The agent MemCtrl trains itself (memctrl/agent): a tiny LLaVA trained from scratch by behaviour cloning on
# BabyAI-EB's train split, at most 20 minutes on 2 CPU cores. Every setting was chosen on the val split (docs/agent.md).
steps: 8000                           # AdamW steps (batches); on a shared CPU time_limit_min ends it first
batch_size: 8                         # demonstrations (prompts) per step
lr: 6.0e-3                            # peak learning rate
min_lr: 1.0e-4                        # learning rate at the end of the cosine decay
warmup_steps: 100                     # steps of linear warm-up
weight_decay: 0.01                    # AdamW's decoupled weight decay
grad_clip: 1.0                        # max gradient norm
prompt_loss_weight: 1.0               # weight of the prompt's own next-token loss beside the answer's (0 = behaviour
                                      # cloning alone; chosen on val, docs/agent.md); the logged loss is the answer's
time_limit_min: 18                    # min of training wall clock; it stops there, the lr decayed (0 = no limit)
torch_threads: 1                      # intra-op threads; 1: on a shared CPU, 2 stalls in OpenMP barriers (3x slower, measured)
steps_per_chunk: 25                   # batches drawn together (episodes -> demonstrations, grouped by length)
report_window: 50                     # steps averaged for the first/last loss in pretrain.json
checkpoint_every: 100                 # steps between crash-safe checkpoints
val_every: 2000                       # steps between val runs (0 = only at the end)
val_episodes: 2                       # val episodes per subset (complete memory, h = 8); 0 = no validation

# What the agent sees: HFBackbone's options it is trained for (backbone.prompt, ...), identical at test time.
prompt: lean                          # full | compact | lean (prompts.py); lean: no role, action-list or reply line
                                      # (with the phrase tokens, 2.2x the steps a minute and 2.8% -> 15.6% on val at
                                      # equal time: docs/agent.md)
describe_observation: true            # the current observation's text description in the prompt
image_size: 56                        # px, = 7 view tiles x model.patch_size (one patch per tile)
max_new_tokens: 16                    # tokens; the compact answer is about 11 (about 20 with reasoning)
reasoning: false                      # the answer states the teacher's current goal first ("goal: pick up the red
                                      # ball. executable_plan: [...]"; "goal: explore" while its object is unknown)
sighting: false                       # with reasoning: the answer also says at which step the goal's object was last seen
                                      # ("goal: pick up the red ball. seen at step 3. executable_plan: [...]": the current
                                      # step when in view, else the memory entry showing it; teacher.sighting)

# Demonstrations (teacher.py): ContextPlanner with every imperfection off, on contexts from mixed memory policies.
horizons: [2, 4, 8, null]             # context horizons drawn per episode (null = unlimited)
memory_policies: [complete, none, random, rule]   # memory policies drawn per episode, uniformly (teacher.py;
                                      # list one twice to draw it twice as often)
random_rates: [0.25, 0.5, 0.75]       # keep rates of the "random" memory policy, drawn per episode
action_noise: 0.1                     # chance per step of executing a random action (the label stays the teacher's)
memory_goal_repeat: 1                 # times each demonstration whose goal only the memory shows is drawn (the goal's
                                      # object seen before, not in view: teacher.Demonstration.from_memory; 1 = once)
dagger_share: 0.0                     # DAgger: share of episodes the agent itself plays, the teacher labelling
                                      # (0.0 = plain behaviour cloning)
dagger_start: 0.5                     # fraction of the budget (steps or time) spent before DAgger episodes begin
dagger_batch: 8                       # DAgger episodes played in lockstep, one batched agent call per step
vocab_episodes: 100                   # train episodes per subset whose prompts the vocabulary is collected from
init_from: null                       # a trained agent directory to start from (its vocabulary and weights, a new
                                      # optimizer and schedule: a warm restart); null = from scratch. model.layers
                                      # may be r times its layers: each trained layer is then followed by r - 1
                                      # identity layers (zero output projections; memctrl.agent.model.load_deeper)

model:
  patch_size: 8                       # px per view tile and image patch
  vision_hidden_size: 64              # CLIP width
  vision_layers: 2                    # CLIP layers
  vision_heads: 2                     # CLIP attention heads
  hidden_size: 64                     # Llama width (D, the embedding μ reads)
  layers: 2                           # Llama layers
  heads: 2                            # Llama attention heads (2 of width 32: a step 1.22x faster than 4 of 16)
  kv_heads: 2                         # Llama key/value heads
  intermediate_size: 256              # Llama MLP width
  max_positions: 4096                 # tokens; an unlimited-horizon prompt is at most about 1600
