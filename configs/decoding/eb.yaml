# @package backbone
# EmbodiedBench's decoding settings for a local model, over any hf backbone: its RemoteModel(model_type='local')
# decodes with lmdeploy's GenerationConfig(temperature=0, response_format=<its JSON schema>, max_new_tokens=2048),
# and its configs/eb-alf.yaml and eb-hab.yaml render views at resolution 500. HFBackbone is always greedy, so
# temperature 0 needs no key. It applies over any recipe (--config-name eb_...), which may set backbone keys too:
#   python -m memctrl.train backbone=qwen2_5_vl_7b backbone.model=DIR +decoding=eb
#   python -m memctrl.train --config-name eb_alfred_qwen2_5_vl_7b +decoding=eb
max_new_tokens: 2048                  # tokens per response (EmbodiedBench's max_new_tokens)
image_size: 500                       # px, head_rgb resized to 500 x 500 (EmbodiedBench's resolution)
json_schema: true                     # responses held to EmbodiedBench's JSON schema (pip install 'memctrl[json]')
