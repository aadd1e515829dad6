# Any Hugging Face image-text-to-text model as the frozen agent (memctrl/backbones/hf.py). Set backbone.model.
# python -m memctrl.train backbone=hf backbone.model=DIR
# The keys are HFOptions' fields (memctrl/backbones/hf_options.py; tests/test_configs.py holds them equal); the
# model files beside this one start from it and set only what differs.
# Decoding is always greedy (EmbodiedBench's temperature 0). EmbodiedBench's own decoding settings for a local
# model (max_new_tokens 2048, image_size 500 = its resolution, json_schema on) are a preset over any backbone:
#   python -m memctrl.train backbone=qwen2_5_vl_7b +decoding=eb       (configs/decoding/eb.yaml)
kind: hf
model: null                           # a hub id or a local directory holding config.json (required)
dtype: float32                        # float32 | bfloat16 | float16 | auto
device: cpu                           # cpu | cuda | cuda:N
attn_implementation: null             # null: sdpa_unpadded on cpu, else the model default | sdpa | eager
                                      # | flash_attention_2
trust_remote_code: false
embedding_layer: -1                   # hidden-state index pooled for μ (0 = input embeddings, -1 = last)
pooling: last                         # last | mean
max_new_tokens: 256                   # tokens per response
image_size: 224                       # px, observations are resized to this square before the processor
context_images: 0                     # images of the last k kept observations added to the prompt
prompt: full                          # full (EmbodiedBench's prompt) | compact (a short one, for small agents)
describe_observation: true            # put the observation's text description in the prompt (false: image only)
embedding_span: observation           # observation: μ's embedding pools (O_c, I), as in the paper | context: up
                                      # to the end of the memory context too, so μ can tell what is kept
prefix_cache: true                    # reuse each episode's prompt-prefix KV (system text, action list,
                                      # instruction) at every step: same tokens and embeddings, fewer tokens
                                      # prefilled; keeps up to 32 prefixes' KV in device memory | false
json_schema: false                    # true: every response held to EmbodiedBench's JSON schema, as EB decodes
                                      # local models (needs pip install 'memctrl[json]'); EB prompts then drop
                                      # their JSON description | false: free text (the paper's); either way the
                                      # plan is decoded by action name
important_rules: true                 # EB prompts (prompt=eb_alfred|eb_habitat): the paper's Important Rules
                                      # after EB's guidelines | false: EB's system prompt alone
image_first: false                    # EB prompts: false: episode text, header, then the image (the paper's
                                      # layout; prefix_cache reuses the episode text) | true: the image before
                                      # all text, as EB sends it (needs prefix_cache: false; μ's embedding then
                                      # ends after the episode text and the observation's description)
