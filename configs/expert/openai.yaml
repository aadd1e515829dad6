# Any OpenAI-compatible chat-completions endpoint (GPT-4o as in the paper; vLLM, lmdeploy through base_url).
# Needs the openai package: pip install 'memctrl[openai]'.
kind: openai
p_random: 0.0                         # no injected random skills: the model fails on its own
episodes_per_subset: 50               # episodes rolled out per subset
labels: [paper]                       # label rules; hindsight needs BabyAI-EB's object facts
base_url: https://api.openai.com/v1
model: gpt-4o-2024-08-06              # pinned
api_key_env: OPENAI_API_KEY           # name of the environment variable holding the key (never the key)
max_requests: 3000                    # requests per run, retries included
timeout_s: 120                        # s per request
max_retries: 5                        # the client's retries after 429 / 5xx / timeout
temperature: 0.0
max_tokens: 2048                      # tokens per answer
cache_dir: null                       # null = <output_dir>/expert/cache; reruns of cached calls cost nothing
