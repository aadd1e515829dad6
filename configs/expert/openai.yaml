# Any OpenAI-compatible chat-completions endpoint (GPT-4o as in the paper; vLLM, lmdeploy through base_url).
# Needs the openai package: pip install 'memctrl[openai]'.
kind: openai
p_random: 0.0                         # no injected random skills: the model fails on its own
episodes_per_subset: 50               # episodes rolled out per subset
labels: [paper]                       # label rules; hindsight needs BabyAI-EB's object facts
base_url: https://api.openai.com/v1
model: gpt-4o-2024-08-06              # pinned
api_key_env: OPENAI_API_KEY           # name of the environment variable holding the key (never the key)
max_requests: 3000                    # HTTP requests per run, retries included (all chunks, workers and
                                      #   resumes: one count in <output_dir>/expert/requests.json)
timeout_s: 120                        # s per request
max_retries: 5                        # retries after a 429 / 5xx / timeout / non-chat-completion body
temperature: 0.0
max_tokens: 2048                      # tokens per answer
max_response_bytes: 1000000           # bytes per answer body; a larger one is refused (2048 tokens ~ 10 kB)
cache_dir: null                       # null = <output_dir>/expert/cache; reruns of cached calls cost nothing
