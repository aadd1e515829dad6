"""HFBackbone on tiny random Qwen2.5-VL, Qwen2-VL and Gemma-3 checkpoints, and the prompts it sends."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tiny_models import KINDS, SAMPLE_ACTIONS, sample_observation, tiny_model_dir

from memctrl.backbones import prompts
from memctrl.backbones.base import RESPONSE_KEYS, Backbone
from memctrl.backbones.compact_prompts import COMPACT_ROLE, compact_answer
from memctrl.backbones.decoding import decode_plan
from memctrl.backbones.hf import HFBackbone
from memctrl.memory import MemoryEntry

INSTRUCTION = "pick up the red ball"
MAX_NEW_TOKENS = 12


def entry(
    step: int, action: str = "turn left", feedback: str = "Last action executed successfully."
) -> MemoryEntry:
    return MemoryEntry(sample_observation(step=step, seed=100 + step), action, feedback, step=step)


def batch() -> tuple[list, list, list, list]:
    """Three episodes whose prompts differ in length (so the batch is left-padded) and in images."""
    observations = [sample_observation(step=i, side=side, seed=i) for i, side in enumerate((40, 64, 97))]
    contexts = [
        [],
        [entry(0)],
        [entry(0), entry(1, "open the grey door", "Last action is invalid."), entry(2)],
    ]
    action_names = [SAMPLE_ACTIONS, SAMPLE_ACTIONS[:3], SAMPLE_ACTIONS[2:] + ["open the red door"]]
    return observations, [INSTRUCTION, "open the grey door", "go to the blue key"], contexts, action_names


@pytest.fixture(scope="module", params=KINDS)
def backbone(request) -> HFBackbone:
    return HFBackbone(str(tiny_model_dir(request.param)), max_new_tokens=MAX_NEW_TOKENS, image_size=56)


class CallCounter:
    """Records the length of every forward's input: L of ``(B, L, D)`` embeddings, else the leading size."""

    def __init__(self, module: torch.nn.Module) -> None:
        self.lengths: list[int] = []
        self.handle = module.register_forward_pre_hook(self._record, with_kwargs=True)

    def _record(self, module, args, kwargs) -> None:
        tensors = [kwargs.get(key) for key in ("inputs_embeds", "hidden_states", "pixel_values")] + list(args)
        tensor = next(t for t in tensors if isinstance(t, torch.Tensor))
        self.lengths.append(tensor.shape[1] if tensor.dim() == 3 else tensor.shape[0])


# --- prompts -------------------------------------------------------------------------------------------------------


def test_action_prompt_has_embodiedbench_shape_and_paper_rules():
    context = [
        entry(0, "navigate to the red ball"),
        entry(3, "open the grey door", "Last action is invalid."),
    ]
    messages, images = prompts.action_messages(
        sample_observation(), "pick up the red ball.", context, SAMPLE_ACTIONS
    )
    content = messages[0]["content"]
    # The episode's constant text first (system prompt, action list, instruction), then the observation.
    assert [item["type"] for item in content] == ["text", "image", "text"]
    header = "\n\n## Current observation: " + sample_observation()["description"] + "\n## Current view:"
    assert content[0]["text"] == prompts.episode_text("pick up the red ball.", SAMPLE_ACTIONS) + header
    assert prompts.episode_lead(messages, "pick up the red ball.", "full") == prompts.episode_text(
        "pick up the red ball", SAMPLE_ACTIONS
    )
    text = content[0]["text"] + content[2]["text"]
    assert "Step 3, action" in content[2]["text"] and "Step 3, action" not in content[0]["text"]
    assert "action id 0: turn left, \naction id 1: turn right" in text
    assert f"(0 ~ {len(SAMPLE_ACTIONS) - 1})" in text
    assert prompts.IMPORTANT_RULES in text and "The action_id must be picked from the available ids" in text
    assert "Step 3, action: open the grey door, env feedback: Last action is invalid." in text
    assert "Step 0, observation: You see a red ball" in text
    assert all(key in text for key in RESPONSE_KEYS)
    assert "human instruction is: pick up the red ball." in text  # trailing period not doubled
    # Only this episode's skills are described.
    assert "Navigate to:" in text and "Go through:" in text and "Slice:" not in text
    assert len(images) == 1 and images[0] is not None


def test_first_step_prompt_has_no_memory_block():
    messages, _ = prompts.action_messages(sample_observation(), INSTRUCTION, [], SAMPLE_ACTIONS)
    assert [item["type"] for item in messages[0]["content"]] == ["text", "image", "text"]
    assert "Your memory" not in messages[0]["content"][2]["text"]


def test_context_images_are_the_last_k_kept_oldest_first():
    context = [entry(i) for i in range(4)]
    observation = sample_observation()
    messages, images = prompts.action_messages(
        observation, INSTRUCTION, context, SAMPLE_ACTIONS, context_images=2
    )
    assert sum(item["type"] == "image" for item in messages[0]["content"]) == len(images) == 3
    assert images[0] is observation["head_rgb"]
    assert images[1] is context[2].observation["head_rgb"] and images[2] is context[3].observation["head_rgb"]


def test_embed_and_keep_prompts_start_like_the_action_prompt():
    observation = sample_observation()
    action, _ = prompts.action_messages(observation, INSTRUCTION, [entry(0)], SAMPLE_ACTIONS)
    embed, _ = prompts.embed_messages(observation, INSTRUCTION, action_names=SAMPLE_ACTIONS)
    keep, _ = prompts.keep_messages(observation, INSTRUCTION, [entry(0)])
    assert embed[0]["content"] == action[0]["content"][:2]  # episode text and header, image
    # The keep question opens with its own constant text, then the same header and image.
    header = prompts.observation_header(observation, INSTRUCTION)
    assert keep[0]["content"][0]["text"].endswith("human instruction is: pick up the red ball." + header)
    assert keep[0]["content"][1] == action[0]["content"][1]
    assert "Step 0, action" in keep[0]["content"][2]["text"] and "yes or no" in keep[0]["content"][2]["text"]


def test_prompt_errors_name_the_problem():
    with pytest.raises(ValueError, match="action_names is empty"):
        prompts.action_messages(sample_observation(), INSTRUCTION, [], [])


# --- the backbone --------------------------------------------------------------------------------------------------


def test_is_a_backbone_with_the_text_models_width(backbone):
    assert isinstance(backbone, Backbone)
    assert backbone.embedding_dim == backbone.model.config.get_text_config().hidden_size == 32
    observations, instructions, contexts, names = batch()
    texts, embeddings = backbone.act_and_embed(observations, instructions, contexts, names)
    assert embeddings.shape == (3, backbone.embedding_dim) and embeddings.dtype == torch.float32
    assert len(texts) == 3 and all(isinstance(text, str) for text in texts)
    assert backbone.embed(observations[0], instructions[0], action_names=names[0]).shape == (backbone.embedding_dim,)
    assert not torch.allclose(embeddings[0], embeddings[1])  # different observations, different embeddings


def test_one_prefill_per_step(backbone):
    """The language model sees the full prompt once; every later forward is a single new token (without the
    prefix cache; test_prefix_cache.py counts the forwards with it)."""
    backbone = HFBackbone(backbone.name, max_new_tokens=MAX_NEW_TOKENS, image_size=56, prefix_cache=False)
    language_model = backbone.model.model.language_model
    inner = backbone.model.model
    vision = inner.visual if hasattr(inner, "visual") else inner.vision_tower
    observations, instructions, contexts, names = batch()
    prompt_len = backbone._encode(
        [
            prompts.action_messages(*args)
            for args in zip(observations, instructions, contexts, names, strict=True)
        ]
    )["input_ids"].shape[1]
    text_calls, vision_calls = CallCounter(language_model), CallCounter(vision)
    try:
        texts, _ = backbone.act_and_embed(observations, instructions, contexts, names)
    finally:
        text_calls.handle.remove()
        vision_calls.handle.remove()
    assert text_calls.lengths[0] == prompt_len
    assert text_calls.lengths[1:] == [1] * (len(text_calls.lengths) - 1)
    # The prefill yields token 1, then one forward per later token.
    assert len(text_calls.lengths) <= MAX_NEW_TOKENS
    assert len(vision_calls.lengths) == 1  # all images of the batch encoded once


def test_cached_continuation_equals_one_plain_generate(backbone):
    observations, instructions, contexts, names = batch()
    texts, _ = backbone.act_and_embed(observations, instructions, contexts, names)
    chats = [
        prompts.action_messages(*args)
        for args in zip(observations, instructions, contexts, names, strict=True)
    ]
    inputs = backbone._encode(chats)
    with torch.inference_mode():
        sequences = backbone.model.generate(
            **inputs, generation_config=backbone._generation_config(MAX_NEW_TOKENS)
        )
    reference = [backbone._decode(row) for row in sequences[:, inputs["input_ids"].shape[1] :]]
    assert texts == reference


def test_batched_equals_unbatched(backbone):
    observations, instructions, contexts, names = batch()
    texts, embeddings = backbone.act_and_embed(observations, instructions, contexts, names)
    keeps = backbone.should_keep_batch(observations, instructions, contexts)
    for i in range(3):
        text, embedding = backbone.act_and_embed(
            [observations[i]], [instructions[i]], [contexts[i]], [names[i]]
        )
        assert text[0] == texts[i]
        assert decode_plan(text[0], names[i]) == decode_plan(texts[i], names[i])
        torch.testing.assert_close(embedding[0], embeddings[i], atol=1e-5, rtol=1e-4)
        assert backbone.should_keep(observations[i], instructions[i], contexts[i]) == keeps[i]


def test_embedding_depends_only_on_observation_instruction_and_action_names(backbone):
    observations, instructions, contexts, names = batch()
    _, embeddings = backbone.act_and_embed(observations, instructions, contexts, names)
    torch.testing.assert_close(
        backbone.embed_batch(observations, instructions, None, names), embeddings, atol=1e-5, rtol=1e-4
    )
    other_memory = [[entry(5, "turn right")], [], [entry(7)]]
    _, again = backbone.act_and_embed(observations, instructions, other_memory, names)
    torch.testing.assert_close(again, embeddings, atol=1e-5, rtol=1e-4)
    # The action list is part of the episode text before the observation, so it is read (the memory is not).
    _, other_actions = backbone.act_and_embed(observations, instructions, contexts, [SAMPLE_ACTIONS] * 3)
    assert not torch.allclose(other_actions[1], embeddings[1], atol=1e-4)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("layer", [0, 1, -1])
def test_embedding_is_the_hidden_state_at_the_current_images_last_token(kind, layer):
    backbone = HFBackbone(str(tiny_model_dir(kind)), image_size=56, embedding_layer=layer)
    observation = sample_observation()
    chat = prompts.embed_messages(observation, INSTRUCTION, action_names=SAMPLE_ACTIONS)
    inputs = backbone._encode([chat])  # one row: no padding
    ids = inputs["input_ids"][0].tolist()
    last_image = len(ids) - 1 - ids[::-1].index(backbone.image_token_id)
    with torch.inference_mode():
        hidden = backbone.model(**inputs, output_hidden_states=True).hidden_states  # every layer
    embedding = backbone.embed(observation, INSTRUCTION, action_names=SAMPLE_ACTIONS)
    torch.testing.assert_close(embedding, hidden[layer][0, last_image].float())


def test_pooling_and_layer_options_change_the_embedding():
    directory = str(tiny_model_dir("qwen2_vl"))
    observation = sample_observation()
    last = HFBackbone(directory, image_size=56).embed(observation, INSTRUCTION, action_names=SAMPLE_ACTIONS)
    mean = HFBackbone(directory, image_size=56, pooling="mean").embed(
        observation, INSTRUCTION, action_names=SAMPLE_ACTIONS
    )
    first_layer = HFBackbone(directory, image_size=56, embedding_layer=0).embed(
        observation, INSTRUCTION, action_names=SAMPLE_ACTIONS
    )
    assert not torch.allclose(last, mean) and not torch.allclose(last, first_layer)


def test_context_images_reach_the_model():
    backbone = HFBackbone(
        str(tiny_model_dir("qwen2_5_vl")), max_new_tokens=2, image_size=56, context_images=2
    )
    observations, instructions, contexts, names = batch()
    vision_calls = CallCounter(backbone.model.model.visual)
    try:
        _, embeddings = backbone.act_and_embed(observations, instructions, contexts, names)
    finally:
        vision_calls.handle.remove()
    # Images: 1 + 0, 1 + 1 and 1 + 2 (the last two of three kept); Qwen's tower sees their patches flattened.
    patches_per_image = (56 // 14) ** 2
    assert vision_calls.lengths == [(1 + 2 + 3) * patches_per_image]
    torch.testing.assert_close(
        backbone.embed_batch(observations, instructions, None, names), embeddings, atol=1e-5, rtol=1e-4
    )


def test_frozen_and_embeddings_usable_by_a_trained_head():
    backbone = HFBackbone(str(tiny_model_dir("gemma3")), max_new_tokens=4, image_size=56)
    assert not backbone.model.training
    assert not any(p.requires_grad for p in backbone.model.parameters())
    before = {name: p.clone() for name, p in backbone.model.state_dict().items()}
    observations, instructions, contexts, names = batch()
    _, embeddings = backbone.act_and_embed(observations, instructions, contexts, names)
    backbone.should_keep(observations[0], instructions[0], contexts[0])
    after = backbone.model.state_dict()
    assert all(torch.equal(before[name], after[name]) for name in before)
    assert not embeddings.is_inference() and not embeddings.requires_grad and embeddings.grad_fn is None
    head = torch.nn.Linear(backbone.embedding_dim, 1)
    head(embeddings).sum().backward()  # a head trains on stored embeddings; no graph reaches the backbone
    assert head.weight.grad is not None


def test_bfloat16_runs_and_returns_float32():
    backbone = HFBackbone(str(tiny_model_dir("qwen2_vl")), dtype="bfloat16", max_new_tokens=3, image_size=56)
    assert backbone.model.dtype == torch.bfloat16
    _, embeddings = backbone.act_and_embed(*batch())
    assert embeddings.dtype == torch.float32 and torch.isfinite(embeddings).all()


def test_from_config_builds_and_validates():
    cfg = {"kind": "hf", "model": str(tiny_model_dir("qwen2_vl")), "max_new_tokens": 5, "image_size": 56}
    backbone = HFBackbone.from_config({**cfg, "attn_implementation": None})
    assert backbone.max_new_tokens == 5 and backbone.image_size == 56 and backbone.embedding_dim == 32
    with pytest.raises(ValueError, match=r"unknown backbone keys \['p_distract'\]"):  # no planner keys in an HF block
        HFBackbone.from_config({**cfg, "p_distract": 0.06})
    with pytest.raises(ValueError, match=r"unknown backbone keys \['layers'\].*valid:"):
        HFBackbone.from_config({**cfg, "layers": 3})
    with pytest.raises(ValueError, match="kind 'hf' only"):
        HFBackbone.from_config({**cfg, "kind": "planner"})
    with pytest.raises(ValueError, match="backbone.model is required"):
        HFBackbone.from_config({**cfg, "model": None})


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"pooling": "max"}, r"pooling 'max' is not supported; valid: \('last', 'mean'\)"),
        ({"dtype": "int8"}, r"dtype 'int8' is not supported; valid:"),
        ({"embedding_layer": 3}, r"embedding_layer 3 is out of range .* valid: -3 \.\. 2"),
        ({"max_new_tokens": 0}, "max_new_tokens must be >= 1"),
        (
            {"attn_implementation": "sdpa_unpaded"},
            r"'sdpa_unpaded' is not supported; valid: .*'sdpa_unpadded'",
        ),
    ],
)
def test_bad_options_fail_at_start_up(kwargs, match):
    with pytest.raises(ValueError, match=match):
        HFBackbone(str(tiny_model_dir("qwen2_vl")), **kwargs)


def test_bad_observation_image_is_named():
    backbone = HFBackbone(str(tiny_model_dir("qwen2_vl")), max_new_tokens=2, image_size=56)
    observation = {**sample_observation(), "head_rgb": np.zeros((32, 32), dtype=np.float32)}
    with pytest.raises(ValueError, match=r"head_rgb'\] must be a uint8 H×W×3 array, got float32 \(32, 32\)"):
        backbone.embed(observation, INSTRUCTION, action_names=SAMPLE_ACTIONS)


def test_missing_local_model_says_how_to_point_at_a_directory(tmp_path):
    with pytest.raises(
        OSError, match=r"no-such-model': no such directory. Set backbone.model to the directory"
    ):
        HFBackbone(str(tmp_path / "no-such-model"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(OSError, match="is a directory but holds no config.json that transformers can load"):
        HFBackbone(str(tmp_path / "empty"))


def test_undownloadable_hub_id_says_how_to_point_at_a_directory(monkeypatch):
    import huggingface_hub.constants

    # No network attempts (each would retry for about 20 s here).
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    with pytest.raises(OSError, match=r"could not be downloaded.*hf download memctrl-test/no-such-model"):
        HFBackbone("memctrl-test/no-such-model")


def test_text_only_model_names_the_supported_classes(tmp_path):
    from transformers import Qwen2Config, Qwen2ForCausalLM

    config = Qwen2Config(
        vocab_size=64,
        hidden_size=16,
        intermediate_size=32,
        num_hidden_layers=1,
        num_attention_heads=2,
        num_key_value_heads=1,
    )
    Qwen2ForCausalLM(config).save_pretrained(tmp_path)
    with pytest.raises(
        ValueError, match=r"'qwen2' model \(Qwen2ForCausalLM\).*Gemma3ForConditionalGeneration"
    ):
        HFBackbone(str(tmp_path))


# --- prompt styles and the embedding span ----------------------------------------------------------------------------


def test_compact_prompt_is_header_image_memory_then_actions():
    observation = sample_observation(step=4)
    context = [
        entry(0, "navigate to the red ball"),
        entry(2, "open the grey door", "Last action is invalid."),
    ]
    messages, images = prompts.action_messages(
        observation, INSTRUCTION, context, SAMPLE_ACTIONS, style="compact"
    )
    content = messages[0]["content"]
    assert [item["type"] for item in content] == ["text", "image", "text", "text"]
    header, memory, tail = content[0]["text"], content[2]["text"], content[3]["text"]
    assert (
        header.startswith(COMPACT_ROLE)
        and "Step 4." in header
        and observation["description"] in header
    )
    assert (
        "Step 2: You see a red ball" in memory
        and "Action: open the grey door. Last action is invalid." in memory
    )
    assert "Actions: turn left, turn right, navigate to the red ball" in tail and "executable_plan: [" in tail
    assert decode_plan(compact_answer("pick up the red ball"), SAMPLE_ACTIONS) == [
        "pick up the red ball"
    ]
    embed, _ = prompts.embed_messages(observation, INSTRUCTION, style="compact")
    assert embed[0]["content"] == content[:2]  # header and image first: the observation span is (O_c, I) only
    assert len(images) == 1


def test_memory_first_moves_only_the_memory():
    observation, context = sample_observation(), [entry(0), entry(1)]
    plain, _ = prompts.action_messages(observation, INSTRUCTION, context, SAMPLE_ACTIONS)
    first, _ = prompts.action_messages(observation, INSTRUCTION, context, SAMPLE_ACTIONS, memory_first=True)
    assert first[0]["content"][:2] == plain[0]["content"][:2]
    assert first[0]["content"][2]["text"] == prompts.memory_block(context)
    assert prompts.render_context(context) not in first[0]["content"][3]["text"]
    embed = prompts.embed_messages(observation, INSTRUCTION, context, action_names=SAMPLE_ACTIONS)
    assert embed[0][0]["content"] == first[0]["content"][:3]


@pytest.mark.parametrize("style", prompts.PROMPT_STYLES)
def test_context_span_reads_the_memory_and_observation_span_does_not(style):
    directory = str(tiny_model_dir("qwen2_5_vl"))
    observations, instructions, contexts, names = batch()
    other = [[entry(5, "turn right")], [entry(3), entry(4)], []]
    embeddings = {}
    for span in ("observation", "context"):
        backbone = HFBackbone(directory, max_new_tokens=2, image_size=56, prompt=style, embedding_span=span)
        assert backbone.embeds_context == (span == "context")
        _, first = backbone.act_and_embed(observations, instructions, contexts, names)
        _, second = backbone.act_and_embed(observations, instructions, other, names)
        # embed() prefills only the span and gives the same embedding as the acting prompt's prefill.
        torch.testing.assert_close(
            backbone.embed_batch(observations, instructions, contexts, names), first, atol=1e-5, rtol=1e-4
        )
        embeddings[span] = (first, second)
    torch.testing.assert_close(*embeddings["observation"], atol=1e-5, rtol=1e-4)
    assert all(not torch.allclose(a, b, atol=1e-4) for a, b in zip(*embeddings["context"], strict=True))


@pytest.mark.parametrize(
    ("style", "span"), [("compact", "observation"), ("compact", "context"), ("full", "context")]
)
def test_one_prefill_per_step_for_every_style_and_span(style, span):
    backbone = HFBackbone(
        str(tiny_model_dir("qwen2_5_vl")), max_new_tokens=MAX_NEW_TOKENS, image_size=56, prompt=style,
        embedding_span=span, prefix_cache=False,
    )  # fmt: skip
    observations, instructions, contexts, names = batch()
    chats = [
        prompts.action_messages(*args, style=style, memory_first=span == "context")
        for args in zip(observations, instructions, contexts, names, strict=True)
    ]
    prompt_len = backbone._encode(chats)["input_ids"].shape[1]
    text_calls = CallCounter(backbone.model.model.language_model)
    vision_calls = CallCounter(backbone.model.model.visual)
    try:
        backbone.act_and_embed(observations, instructions, contexts, names)
    finally:
        text_calls.handle.remove()
        vision_calls.handle.remove()
    assert text_calls.lengths[0] == prompt_len and set(text_calls.lengths[1:]) <= {1}
    assert len(vision_calls.lengths) == 1


def test_prompt_options_from_config_and_bad_values():
    cfg = {"kind": "hf", "model": str(tiny_model_dir("qwen2_vl")), "image_size": 56}
    backbone = HFBackbone.from_config(
        {**cfg, "prompt": "compact", "describe_observation": False, "embedding_span": "context"}
    )
    assert (backbone.prompt, backbone.describe_observation, backbone.embedding_span) == (
        "compact",
        False,
        "context",
    )
    with pytest.raises(ValueError, match=r"prompt 'short' is not supported; valid: \('full', 'compact', 'lean', 'eb_alfred', 'eb_habitat'\)"):
        HFBackbone.from_config({**cfg, "prompt": "short"})
    with pytest.raises(
        ValueError, match=r"embedding_span 'memory' is not supported; valid: \('observation', 'context'\)"
    ):
        HFBackbone.from_config({**cfg, "embedding_span": "memory"})
    with pytest.raises(ValueError, match="context_images needs prompt='full'"):
        HFBackbone.from_config({**cfg, "prompt": "compact", "context_images": 1})
