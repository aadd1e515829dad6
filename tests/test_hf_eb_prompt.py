"""HFBackbone with EmbodiedBench's own prompt (prompt=eb_alfred | eb_habitat): EB's text reaches the model, one
prefill per step (with the prefix cache: EB's system prompt once per episode, then only the rest), and μ's
embedding is ``embed``'s, whose prompt is the acting prompt up to the current image."""

from __future__ import annotations

import pytest
import torch

from memctrl.backbones.hf import HFBackbone
from memctrl.memory import MemoryEntry
from tests.test_hf_backbone import CallCounter
from tests.tiny_models import sample_observation, tiny_model_dir

ACTIONS = ["find a Apple", "pick up the Apple", "find a Fridge", "open the Fridge", "put down the object in hand"]


@pytest.mark.parametrize("prefix_cache", [False, True])
def test_the_eb_prompt_is_prefilled_once_and_keeps_the_embedding_span(prefix_cache):
    model = str(tiny_model_dir("qwen2_5_vl"))
    eb = HFBackbone(model, prompt="eb_alfred", max_new_tokens=4, image_size=56, prefix_cache=prefix_cache)
    full = HFBackbone(model, prompt="full", max_new_tokens=4, image_size=56, prefix_cache=prefix_cache)
    observation = sample_observation()
    context = [MemoryEntry(observation=sample_observation(1), action="find a Apple", feedback="ok", step=0)]
    instruction = "put an apple in the fridge"
    for step in range(2):
        text_calls = CallCounter(eb.model.model.language_model)
        before = eb.prompt_tokens
        _, embedding = eb.act_and_embed([observation], [instruction], [context], [ACTIONS])
        text_calls.handle.remove()
        prefilled = eb.prompt_tokens - before
        # Without reuse one prefill of the whole prompt; with it, the prefix once (step 0), then only the rest.
        prefills = [n for n in text_calls.lengths if n > 1]
        assert sum(prefills) == prefilled and all(n == 1 for n in text_calls.lengths[len(prefills) :])
        assert len(prefills) == (1 + (prefix_cache and step == 0))
        if prefix_cache and step:
            assert prefilled < eb.prompt_tokens_presented / 2 / 10  # EB's system prompt is most of the prompt
    torch.testing.assert_close(embedding[0], eb.embed(observation, instruction, context, action_names=ACTIONS))
    full.act_and_embed([observation], [instruction], [context], [ACTIONS])
    assert eb.prompt_tokens_presented > 2 * full.prompt_tokens_presented  # EB's examples make the prompt longer


def test_the_eb_prompt_refuses_a_context_span():
    with pytest.raises(ValueError, match="needs embedding_span='observation'"):
        HFBackbone(str(tiny_model_dir("qwen2_5_vl")), prompt="eb_habitat", embedding_span="context")
