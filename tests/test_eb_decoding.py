"""EmbodiedBench's decoding contract as options of HFBackbone: responses held to its JSON schema (``json_schema``),
its sampling settings and image size as a preset (``+decoding=eb``), and its prompt's Important Rules block and
image position (``important_rules``, ``image_first``), on a tiny random Qwen2-VL."""

from __future__ import annotations

import functools
import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from memctrl.backbones.decoding import decode_plan
from memctrl.backbones.eb_prompts import (
    EB_JSON_TEMPLATE,
    eb_action_messages,
    eb_embed_messages,
    eb_episode_text,
    eb_span_text,
)
from memctrl.backbones.hf import HFBackbone
from memctrl.backbones.hf_options import HF_KEYS, HFOptions
from memctrl.backbones.json_schema import EB_PLAN_SCHEMA
from memctrl.backbones.prompts import IMPORTANT_RULES
from memctrl.memory import MemoryEntry
from tests.tiny_models import SAMPLE_ACTIONS, sample_observation, tiny_model_dir

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
ALFRED_ACTIONS = ["find a Apple", "pick up the Apple", "find a Fridge", "open the Fridge", "find a Cabinet_2"]
HABITAT_ACTIONS = ["navigate to the sofa", "pick up the apple", "place at the sofa"]
OBS = {"head_rgb": np.zeros((4, 4, 3), np.uint8), "description": "", "env_step": 2, "eval_set": "base"}
INSTRUCTION = "Put an apple in the fridge."
SCHEMA_KEYS = list(EB_PLAN_SCHEMA["properties"])


def entry(step: int, action: str, feedback: str = "Last action executed successfully.") -> MemoryEntry:
    return MemoryEntry(sample_observation(step, seed=100 + step), action, feedback, step=step)


MEMORY = [entry(0, "find a Apple"), entry(3, "", "Last action is invalid.")]


def batch() -> tuple[list, list, list, list]:
    """Two episodes whose prompts differ in length (a left-padded batch), in images and in memory."""
    observations = [sample_observation(step=i, seed=i) for i in range(2)]
    contexts = [[], [entry(0, "turn left"), entry(1, "open the grey door", "Last action is invalid.")]]
    return (
        observations,
        ["pick up the red ball", "open the grey door"],
        contexts,
        [SAMPLE_ACTIONS, SAMPLE_ACTIONS[:3]],
    )


def qwen(kind: str = "qwen2_vl", **options) -> HFBackbone:
    return HFBackbone(str(tiny_model_dir(kind)), image_size=56, **options)


def recorded_prompts(backbone: HFBackbone) -> list[str]:
    """The templated prompts ``backbone`` sends from now on."""
    seen: list[str] = []
    template = backbone._template
    backbone._template = lambda chats: seen.extend(texts := template(chats)) or texts
    return seen


def nudge_to_close(backbone: HFBackbone) -> None:
    """Bias the random model's logits towards the tokens that close a JSON string (``"``), then an array or object
    (``[``, ``]``, ``}`` and a space), so that held to the schema it writes the shortest document the schema allows
    within a few dozen tokens. Left alone, a random model writes one string that never ends."""
    tokenizer = backbone.processor.tokenizer
    bias = torch.zeros(backbone.model.lm_head.out_features)
    for token_id in range(len(tokenizer)):
        text = tokenizer.decode([token_id])
        if text == '"':
            bias[token_id] = 40.0
        elif text and set(text) <= set(" []}"):
            bias[token_id] = 30.0
    backbone.model.lm_head.bias = torch.nn.Parameter(bias, requires_grad=False)


@functools.cache
def _schema_grammar():
    import xgrammar as xgr
    from transformers import AutoTokenizer

    info = xgr.TokenizerInfo.from_huggingface(AutoTokenizer.from_pretrained(tiny_model_dir("qwen2_vl")))
    return xgr.GrammarCompiler(info).compile_json_schema(json.dumps(EB_PLAN_SCHEMA))


def schema_prefix(text: str) -> bool:
    """Whether ``text`` is the start of a document valid under EmbodiedBench's schema (any whitespace)."""
    import xgrammar as xgr

    return xgr.GrammarMatcher(_schema_grammar()).accept_string(text)


# --- json_schema ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["qwen2_vl", "gemma3"])  # a byte-level BPE and a byte-fallback tokenizer
def test_with_json_schema_every_response_is_a_document_of_embodiedbenchs_schema(kind):
    backbone = qwen(kind, json_schema=True, max_new_tokens=128)
    nudge_to_close(backbone)
    observations, instructions, contexts, names = batch()
    texts, _ = backbone.act_and_embed(observations, instructions, contexts, names)
    for text, row_names in zip(texts, names, strict=True):
        document = json.loads(text)  # raises if the response is not a whole JSON document
        assert list(document) == SCHEMA_KEYS and all(
            isinstance(document[key], str) for key in SCHEMA_KEYS[:3]
        )
        assert document["executable_plan"] == [] and decode_plan(text, row_names) == []
    # The same nudged model unconstrained writes no JSON at all: the schema, not the bias, makes the document.
    free = qwen(kind, max_new_tokens=16)
    nudge_to_close(free)
    assert not any(
        text.startswith("{") for text in free.act_and_embed(observations, instructions, contexts, names)[0]
    )


def test_with_json_schema_a_random_model_writes_a_schema_prefix_and_the_embedding_is_unchanged():
    observations, instructions, contexts, names = batch()
    held, free = qwen(json_schema=True, max_new_tokens=32), qwen(max_new_tokens=32)
    texts, embeddings = held.act_and_embed(observations, instructions, contexts, names)
    free_texts, free_embeddings = free.act_and_embed(observations, instructions, contexts, names)
    # Cut off by max_new_tokens inside a string, each response is still the start of a valid document.
    assert all(text.startswith('{"visual_state_description": "') and schema_prefix(text) for text in texts)
    assert not any(schema_prefix(text) for text in free_texts)
    torch.testing.assert_close(embeddings, free_embeddings)  # the schema only masks the sampled tokens
    # The keep question (μ_Simple) is answered freely, as without the schema.
    assert held.should_keep_batch(observations, instructions, contexts) == free.should_keep_batch(
        observations, instructions, contexts
    )


def test_json_schema_off_leaves_the_response_of_one_plain_generate():
    observations, instructions, contexts, names = batch()
    backbone = qwen(max_new_tokens=12)
    assert backbone.schema is None
    sent = recorded_prompts(backbone)
    texts, _ = backbone.act_and_embed(observations, instructions, contexts, names)
    inputs = backbone.processor(
        text=sent,
        images=[[backbone._image(obs["head_rgb"])] for obs in observations],
        padding=True,
        add_special_tokens=False,
        return_tensors="pt",
    )
    with torch.inference_mode():  # today's path: greedy, no logits processor
        sequences = backbone.model.generate(**inputs, generation_config=backbone._generation_config(12))
    assert texts == [backbone._decode(row) for row in sequences[:, inputs["input_ids"].shape[1] :]]


def test_with_json_schema_the_eb_prompt_drops_its_json_description_as_embodiedbench_does():
    for json_schema in (False, True):
        backbone = qwen(prompt="eb_habitat", json_schema=json_schema, max_new_tokens=2)
        sent = recorded_prompts(backbone)
        backbone.act_and_embed([OBS | {"head_rgb": sample_observation()["head_rgb"]}], [INSTRUCTION], [[]],
                               [HABITAT_ACTIONS])  # fmt: skip
        assert (EB_JSON_TEMPLATE.strip() in sent[0]) is not json_schema


def test_a_missing_xgrammar_names_the_extra_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "xgrammar", None)  # import xgrammar now raises ImportError
    with pytest.raises(
        ImportError, match=r"pip install 'memctrl\[json\]' \(or set backbone.json_schema=false\)"
    ):
        HFOptions(model="DIR", json_schema=True)
    HFOptions(model="DIR")  # off, nothing is imported


def test_json_schema_needs_a_prompt_that_asks_for_embodiedbenchs_json():
    with pytest.raises(
        ValueError, match=r"the compact prompt does not ask for; valid prompts with it: \('full'"
    ):
        HFOptions(model="DIR", prompt="compact", json_schema=True)


# --- the preset ----------------------------------------------------------------------------------------------------


def _compose(overrides: list[str], name: str = "default"):
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        return compose(config_name=name, overrides=overrides)


@pytest.mark.parametrize(
    ("name", "overrides"),
    [
        ("default", ["backbone=hf", "backbone.model=DIR"]),
        ("default", ["backbone=qwen2_5_vl_7b"]),
        ("eb_alfred_qwen2_5_vl_7b", []),
    ],
)
def test_the_eb_decoding_preset_sets_embodiedbenchs_settings_over_any_backbone(name, overrides):
    plain, eb = _compose(overrides, name).backbone, _compose([*overrides, "+decoding=eb"], name).backbone
    assert (eb.max_new_tokens, eb.image_size, eb.json_schema) == (2048, 500, True)
    assert set(eb) == set(plain) == {"kind", *HF_KEYS}  # the preset sets existing keys only
    changed = {key for key in eb if eb[key] != plain[key]}
    assert changed <= {"max_new_tokens", "image_size", "json_schema"} and "json_schema" in changed
    HFOptions(**{key: value for key, value in eb.items() if key != "kind"})  # a valid set of options
    # Decoding is greedy in every HFBackbone: EmbodiedBench's temperature 0.
    generation = qwen()._generation_config(8)
    assert generation.do_sample is False and generation.num_beams == 1


# --- the prompt options --------------------------------------------------------------------------------------------


def _digest(chat) -> str:
    return hashlib.sha256(json.dumps(chat[0], sort_keys=True).encode()).hexdigest()[:16]


@pytest.mark.parametrize(
    ("env", "observation", "context", "names", "kwargs", "digest"),
    [
        ("eb_alfred", OBS, [], ALFRED_ACTIONS, {}, "f731e169694624ff"),
        ("eb_alfred", OBS, MEMORY, ALFRED_ACTIONS, {"json_template": False}, "14a54d3d528e5d6c"),
        ("eb_habitat", OBS | {"description": "You see a sofa."}, MEMORY, HABITAT_ACTIONS, {"context_images": 1},
         "a9e24812e0a4269e"),
        ("eb_alfred", OBS | {"eval_set": "long_horizon"}, MEMORY[:1], ALFRED_ACTIONS, {}, "e721c29e06326066"),
    ],
)  # fmt: skip
def test_the_defaults_leave_the_eb_prompt_byte_identical(env, observation, context, names, kwargs, digest):
    # The digests are of the prompt as it was before these options existed (commit 1b67a4f).
    implicit = eb_action_messages(observation, INSTRUCTION, context, names, env=env, **kwargs)
    explicit = eb_action_messages(observation, INSTRUCTION, context, names, env=env, **kwargs,
                                  important_rules=True, image_first=False)  # fmt: skip
    assert implicit[0] == explicit[0] and _digest(implicit) == digest


def test_important_rules_false_removes_only_the_rules_block():
    for context in ([], MEMORY):
        with_rules = eb_action_messages(OBS, INSTRUCTION, context, ALFRED_ACTIONS, env="eb_alfred")[0]
        without = eb_action_messages(OBS, INSTRUCTION, context, ALFRED_ACTIONS, env="eb_alfred",
                                     important_rules=False)[0]  # fmt: skip
        first, rules_free = with_rules[0]["content"][0]["text"], without[0]["content"][0]["text"]
        assert (
            IMPORTANT_RULES not in rules_free and first.replace("\n" + IMPORTANT_RULES, "", 1) == rules_free
        )
        assert with_rules[0]["content"][1:] == without[0]["content"][1:]


def test_image_first_puts_the_image_before_all_text_as_embodiedbench_does():
    for context, observation in (([], OBS), (MEMORY, OBS | {"description": "You see a fridge."})):
        default, _ = eb_action_messages(observation, INSTRUCTION, context, ALFRED_ACTIONS, env="eb_alfred")
        messages, images = eb_action_messages(observation, INSTRUCTION, context, ALFRED_ACTIONS, env="eb_alfred",
                                              image_first=True)  # fmt: skip
        content = messages[0]["content"]
        assert [item["type"] for item in content] == ["image", "text"]
        assert images[0] is observation["head_rgb"]
        episode = eb_episode_text("eb_alfred", INSTRUCTION, ALFRED_ACTIONS, first_step=not context)
        # The same text, in one item after the image; the header only describes the observation.
        description = (
            f"\n\n## Current observation: {observation['description']}" if context else ""
        )  # OBS: none
        assert content[1]["text"] == episode + description + default[0]["content"][2]["text"]
        assert "## Current view:" not in content[1]["text"]
        span = eb_span_text(observation, INSTRUCTION, context, ALFRED_ACTIONS, env="eb_alfred")
        assert span == episode + description and content[1]["text"].startswith(span)
    # Context images keep their place after the history, with their step labels.
    messages, _ = eb_action_messages(OBS, INSTRUCTION, MEMORY, ALFRED_ACTIONS, env="eb_alfred", image_first=True,
                                     context_images=1)  # fmt: skip
    assert [item["type"] for item in messages[0]["content"]] == ["image", "text", "image", "text"]
    # The embedding prompt: the image, the span, and the sentence that follows it in the acting prompt.
    embed, _ = eb_embed_messages(OBS, INSTRUCTION, MEMORY, ALFRED_ACTIONS, env="eb_alfred", image_first=True)
    assert embed[0]["content"][1]["text"] == eb_span_text(OBS, INSTRUCTION, MEMORY, ALFRED_ACTIONS,
                                                          env="eb_alfred") + "\n\n The action history:"  # fmt: skip


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"important_rules": False}, r"important_rules=false is an option of EmbodiedBench's own prompt: it needs "
                                     r"prompt in \('eb_alfred', 'eb_habitat'\), got prompt='full'"),
        ({"image_first": True, "prefix_cache": False}, r"image_first=true is an option of EmbodiedBench's own"),
        ({"prompt": "eb_alfred", "image_first": True}, r"no prompt prefix stays the same .* prefix_cache=false"),
    ],
)  # fmt: skip
def test_prompt_options_fail_where_they_mean_nothing(options, match):
    with pytest.raises(ValueError, match=match):
        HFOptions(model="DIR", **options)


def test_with_the_image_first_the_embedding_ends_after_the_episode_text_and_description():
    backbone = qwen(prompt="eb_habitat", image_first=True, prefix_cache=False, max_new_tokens=2)
    observations = [sample_observation(step=i, seed=i) | {"eval_set": "base"} for i in range(2)]
    instructions, names = ["move the apple to the sofa", "pick up the apple"], [HABITAT_ACTIONS] * 2
    contexts = [[], [entry(0, "navigate to the sofa")]]
    _, embeddings = backbone.act_and_embed(observations, instructions, contexts, names)
    # act_and_embed's prompt and embed's give the same embedding (batched and left-padded, and one at a time).
    close = functools.partial(torch.testing.assert_close, atol=1e-5, rtol=1e-4)
    close(backbone.embed_batch(observations, instructions, contexts, names), embeddings)
    close(backbone.embed(observations[1], instructions[1], contexts[1], action_names=names[1]), embeddings[1])
    # It is the hidden state at the span's last token, the end of the description (after the episode text).
    chat = eb_embed_messages(observations[1], instructions[1], contexts[1], names[1], env="eb_habitat",
                             image_first=True)  # fmt: skip
    inputs = backbone._encode([chat])
    ids = inputs["input_ids"][0].tolist()
    span = eb_span_text(observations[1], instructions[1], contexts[1], names[1], env="eb_habitat")
    decode = backbone.processor.tokenizer.decode
    last = next(n for n in reversed(range(len(ids))) if decode(ids[: n + 1]).endswith(span.split("\n")[-1]))
    assert ids.index(backbone.image_token_id) < last  # after the image
    with torch.inference_mode():
        hidden = backbone.model(**inputs, output_hidden_states=True).hidden_states[-1]
    close(embeddings[1], hidden[0, last].float())
    # The span reads the instruction (after the image) and not the memory.
    other = [[], [entry(5, "pick up the apple", "Last action is invalid.")]]
    _, changed = backbone.act_and_embed(observations, ["open the fridge", instructions[1]], other, names)
    assert not torch.allclose(changed[0], embeddings[0], atol=1e-4)  # another instruction
    close(changed[1], embeddings[1])  # another memory
