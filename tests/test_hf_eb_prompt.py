"""HFBackbone with EmbodiedBench's own prompt (prompt=eb_alfred | eb_habitat): EB's text reaches the model, one
prefill per step, and μ's embedding is the same as with any other prompt that starts with the same header."""

from __future__ import annotations

import pytest
import torch

from memctrl.backbones.hf import HFBackbone
from memctrl.memory import MemoryEntry
from tests.test_hf_backbone import CallCounter
from tests.tiny_models import sample_observation, tiny_model_dir

ACTIONS = ["find a Apple", "pick up the Apple", "find a Fridge", "open the Fridge", "put down the object in hand"]


def test_the_eb_prompt_is_prefilled_once_and_keeps_the_embedding_span():
    model = str(tiny_model_dir("qwen2_5_vl"))
    eb = HFBackbone(model, prompt="eb_alfred", max_new_tokens=4, image_size=56)
    full = HFBackbone(model, prompt="full", max_new_tokens=4, image_size=56)
    observation = sample_observation()
    context = [MemoryEntry(observation=sample_observation(1), action="find a Apple", feedback="ok", step=0)]
    text_calls = CallCounter(eb.model.model.language_model)
    _, embedding = eb.act_and_embed([observation], ["put an apple in the fridge"], [context], [ACTIONS])
    text_calls.handle.remove()
    prompt_len = eb.prompt_tokens
    assert text_calls.lengths[0] == prompt_len and all(n == 1 for n in text_calls.lengths[1:])  # one prefill
    torch.testing.assert_close(embedding[0], full.embed(observation, "put an apple in the fridge"))
    assert eb.prompt_tokens > full.prompt_tokens  # EB's examples make the prompt much longer


def test_the_eb_prompt_refuses_a_context_span():
    with pytest.raises(ValueError, match="needs embedding_span='observation'"):
        HFBackbone(str(tiny_model_dir("qwen2_5_vl")), prompt="eb_habitat", embedding_span="context")
