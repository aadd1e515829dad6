"""``prefix_cache``: reusing each episode's prompt-prefix KV gives the same tokens and embeddings as prefilling it.

Three families, each with its own position and mask handling: Qwen2.5-VL (M-RoPE with ``rope_deltas``), Gemma-3
(bidirectional image blocks from ``token_type_ids``, sliding windows shorter than the prefixes) and LLaVA (the trained
agent's architecture, ``memctrl.agent.model``). Batches hold episodes whose prefixes (instructions, action lists) and
memories differ in length, so rows are padded differently and each row re-prefills a different prefix tail.
"""

from __future__ import annotations

import pytest
import torch
from test_attention import spy_attention
from test_hf_backbone import INSTRUCTION, CallCounter, batch, entry
from tiny_models import LLAVA, SAMPLE_ACTIONS, sample_observation, tiny_model_dir

from memctrl.backbones import prompts
from memctrl.backbones.compact_prompts import compact_lead
from memctrl.backbones.hf import HFBackbone
from memctrl.backbones.prefix_cache import PrefixCache, prefix_lengths

FAMILIES = ("qwen2_5_vl", "gemma3", LLAVA)
IMAGE_SIZE = {"qwen2_5_vl": 56, "gemma3": 56, LLAVA: 28}  # px


def pair(kind: str, **kwargs) -> tuple[HFBackbone, HFBackbone]:
    """The same checkpoint without and with reuse; responses are the generated token ids (random models often
    emit special tokens, which decoding drops), so equal texts mean equal tokens."""
    backbones = tuple(
        HFBackbone(str(tiny_model_dir(kind)), max_new_tokens=6, image_size=IMAGE_SIZE[kind], prefix_cache=on,
                   **kwargs)
        for on in (False, True)
    )  # fmt: skip
    for backbone in backbones:
        backbone._decode = lambda row: str(row.tolist())
    return backbones


def episode_steps(size: int) -> list[tuple[list, list, list, list]]:
    """Two steps of ``size`` episodes: the memory grows between them, the episode text stays."""
    observations, instructions, contexts, names = (column[:size] for column in batch())
    later = [sample_observation(step=5 + i, seed=50 + i) for i in range(size)]
    grown = [[*context, entry(4, "open the grey door")] for context in contexts]
    return [(observations, instructions, contexts, names), (later, instructions, grown, names)]


@pytest.mark.parametrize("kind", FAMILIES)
@pytest.mark.parametrize("pooling", ["last", "mean"])
@pytest.mark.parametrize("span", ["observation", "context"])
@pytest.mark.parametrize("size", [1, 3])
def test_reuse_gives_the_same_tokens_and_embeddings(kind, pooling, span, size):
    plain, reusing = pair(kind, pooling=pooling, embedding_span=span)
    for step in episode_steps(size):
        texts, embeddings = plain.act_and_embed(*step)
        reused_texts, reused_embeddings = reusing.act_and_embed(*step)
        assert reused_texts == texts
        torch.testing.assert_close(reused_embeddings, embeddings, atol=1e-5, rtol=1e-4)
    cache = reusing.prefix_cache
    # One prefill per episode's prefix, reused at the second step; the prefixes differ in length.
    assert (cache.misses, cache.hits, len(cache)) == (size, size, size)
    assert len({len(key) for key in cache.entries}) == size
    if kind == "gemma3":  # the prefixes outgrow the sliding window, so the sliding layers really slide
        assert min(map(len, cache.entries)) > reusing.model.config.get_text_config().sliding_window
    # What was presented is what the plain backbone prefilled; the reusing one prefilled less.
    assert reusing.prompt_tokens_presented == plain.prompt_tokens_presented == plain.prompt_tokens
    assert reusing.prompt_tokens < plain.prompt_tokens


@pytest.mark.parametrize("kind", FAMILIES)
def test_each_prefix_is_prefilled_once_then_only_the_rest(kind):
    """Step 1: one forward per episode's prefix (alone, unpadded), then one over the rest of the batch; step 2:
    only the rest. The rest starts where the longest rest does: C = L - max_i (len_i - prefix_i)."""
    _, reusing = pair(kind)
    step = episode_steps(3)[0]
    chats = [prompts.action_messages(*row) for row in zip(*step, strict=True)]
    mask = reusing._encode(chats)["attention_mask"]
    for repeat in range(2):
        calls = CallCounter(reusing.model.model.language_model)
        try:
            reusing.act_and_embed(*step)
        finally:
            calls.handle.remove()
        prefixes = [len(key) for key in reusing.prefix_cache.entries]  # in row order
        rest = max(int(n) - p for n, p in zip(mask.sum(dim=1), prefixes, strict=True))
        prefills = [n for n in calls.lengths if n > 1]
        assert prefills == (prefixes if repeat == 0 else []) + [rest]
        assert set(calls.lengths[len(prefills) :]) <= {1}


@pytest.mark.parametrize("kind", FAMILIES)
def test_embed_and_keep_match_with_reuse(kind):
    plain, reusing = pair(kind)
    observations, instructions, contexts, names = batch()
    _, embeddings = reusing.act_and_embed(observations, instructions, contexts, names)
    torch.testing.assert_close(
        reusing.embed_batch(observations, instructions, contexts, names), embeddings, atol=1e-5, rtol=1e-4
    )
    torch.testing.assert_close(
        reusing.embed(observations[1], instructions[1], contexts[1], action_names=names[1]),
        embeddings[1], atol=1e-5, rtol=1e-4,
    )  # fmt: skip
    for _ in range(2):  # the keep prompt has its own prefix: prefilled, then reused
        assert reusing.should_keep_batch(observations, instructions, contexts) == plain.should_keep_batch(
            observations, instructions, contexts
        )


def test_embodiedbench_prompt_reuses_its_prefix():
    """EB-ALFRED's long system prompt; its example headings change once there is a history (a second prefix)."""
    plain, reusing = pair("qwen2_5_vl", prompt="eb_alfred")
    for step in episode_steps(2) + episode_steps(2)[1:]:
        assert reusing.act_and_embed(*step)[0] == plain.act_and_embed(*step)[0]
    cache = reusing.prefix_cache
    # Episode 0: no history at the first step, a history at the second (another prefix); episode 1 has a history
    # from the start. Three prefixes, the last two steps served from the cache.
    assert (cache.misses, cache.hits, len(cache)) == (3, 3, 3)
    first, _, later = (
        cache.entries
    )  # episode 0's two prefixes: long, and alike up to the first example heading
    assert len(first) > 1000 and first[:400] == later[:400] and first != later


def test_compact_prompt_reuses_only_its_lead():
    """The trained agent's layout is unchanged: its constant prefix is the role line and the instruction."""
    plain, reusing = pair(LLAVA, prompt="compact", describe_observation=True)
    for step in episode_steps(3):
        assert reusing.act_and_embed(*step)[0] == plain.act_and_embed(*step)[0]
    lead = reusing.processor.tokenizer(compact_lead(INSTRUCTION), add_special_tokens=False)["input_ids"]
    key = next(iter(reusing.prefix_cache.entries))
    assert len(lead) - 1 <= len(key) <= len(lead) + 2  # the template's opening plus the lead


def test_prefix_lengths_are_the_prompts_leading_ids():
    backbone = HFBackbone(str(tiny_model_dir("qwen2_5_vl")), image_size=56)
    observations, instructions, contexts, names = batch()
    chats = [
        prompts.action_messages(*row) for row in zip(observations, instructions, contexts, names, strict=True)
    ]
    texts = backbone._template(chats)
    inputs = backbone._encode(chats, texts)
    leads = [text[: text.find("\n\n## Current observation")] for text in texts]
    lengths = prefix_lengths(
        backbone.processor.tokenizer, leads, inputs["input_ids"], inputs["attention_mask"]
    )
    for lead, n, ids, mask in zip(leads, lengths, inputs["input_ids"], inputs["attention_mask"], strict=True):
        alone = backbone.processor.tokenizer(lead, add_special_tokens=False)["input_ids"]
        assert ids[mask.bool()][:n].tolist() == alone[:n] and len(alone) - 2 <= n <= len(alone)


def test_the_cache_keeps_the_most_recent_prefixes():
    backbone = HFBackbone(str(tiny_model_dir("qwen2_5_vl")), max_new_tokens=1, image_size=56)
    cache = PrefixCache(backbone.model, backbone.processor.tokenizer, backbone.embedding_layer, capacity=2)
    backbone.prefix_cache = cache
    observation = sample_observation()
    for instruction in (
        "go to the red ball",
        "open the grey door",
        "go to the red ball",
        "pick up the blue key",
    ):
        backbone.act_and_embed([observation], [instruction], [[]], [SAMPLE_ACTIONS])
    assert len(cache) == 2 and (cache.misses, cache.hits) == (3, 1)
    kept = [backbone.processor.tokenizer.decode(key) for key in cache.entries]
    assert "red ball" in kept[0] and "blue key" in kept[1]  # "open the grey door" was the least recently used


def test_each_episode_lead_is_tokenized_once_while_it_is_cached(monkeypatch):
    """An episode's lead is the same text at every step: the cache tokenizes it once (it cost as much as the whole
    batch's tokenization on EB-ALFRED's ~9,700-token lead), and the lengths it finds are the same."""
    backbone = HFBackbone(str(tiny_model_dir("qwen2_5_vl")), max_new_tokens=1, image_size=56, prefix_cache=True)
    tokenizer, calls = backbone.processor.tokenizer, []

    def counting(text, **kwargs):
        calls.append(text)
        return tokenizer(text, **kwargs)

    monkeypatch.setattr(backbone.prefix_cache, "tokenizer", counting)
    plain = HFBackbone(str(tiny_model_dir("qwen2_5_vl")), max_new_tokens=1, image_size=56)
    for step in episode_steps(3):
        assert backbone.act_and_embed(*step)[0] == plain.act_and_embed(*step)[0]
    leads = len({text for text in calls})
    assert len(calls) == leads >= 1  # each distinct lead once, not once per step and row


def test_full_prompt_embedding_needs_the_action_names():
    backbone = HFBackbone(str(tiny_model_dir("qwen2_5_vl")), image_size=56)
    with pytest.raises(ValueError, match="needs action_names"):
        backbone.embed(sample_observation(), INSTRUCTION)


@pytest.mark.parametrize("kind", ["qwen2_5_vl", LLAVA])
def test_a_step_after_a_reused_prefix_runs_per_row_without_a_mask(kind, monkeypatch):
    """``sdpa_unpadded`` runs the rest of each row against its cached keys (fewer queries than keys) itself,
    building no 4-D mask for the prefill."""
    built, rows = spy_attention(monkeypatch)
    _, reusing = pair(kind)
    reusing.act_and_embed(*episode_steps(3)[0])
    assert set(built) <= {1}  # only decode steps' masks
    assert any(queries < keys for queries, keys in rows)
