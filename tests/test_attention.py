"""sdpa_unpadded: the same attention as transformers' SDPA, computed without the left padding of a batched prefill."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_hf_backbone import batch
from tiny_models import KINDS, tiny_model_dir
from transformers.integrations.sdpa_attention import sdpa_attention_forward
from transformers.masking_utils import causal_mask_function, sdpa_mask

from memctrl.backbones import attention
from memctrl.backbones.hf import HFBackbone

PADS = [0, 3, 7]
LENGTH = 12


class Attention(torch.nn.Module):
    """What transformers' attention functions read from their module."""

    def __init__(self, groups: int) -> None:
        super().__init__()
        self.num_key_value_groups = groups
        self.is_causal = True


def left_padded_mask(pads: list[int], length: int) -> torch.Tensor:
    """The ``(B, 1, L, L)`` mask transformers builds for left-padded causal prompts."""
    padding = torch.arange(length)[None, :] >= torch.tensor(pads)[:, None]
    return sdpa_mask(
        batch_size=len(pads), q_length=length, kv_length=length, mask_function=causal_mask_function,
        attention_mask=padding, allow_is_causal_skip=False,
    )  # fmt: skip


def qkv(groups: int, heads: int = 4, dim: int = 8) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(0)
    shape = (len(PADS), heads // groups, LENGTH, dim)
    query = torch.randn(len(PADS), heads, LENGTH, dim, generator=generator)
    return query, torch.randn(shape, generator=generator), torch.randn(shape, generator=generator)


def test_recognises_left_padding_and_nothing_else():
    mask = left_padded_mask(PADS, LENGTH)
    assert attention.causal_left_padding(mask) == PADS
    bidirectional = mask.clone()
    bidirectional[:, :, 8, 9] = True  # one query sees a later key (Gemma-3's image blocks look like this)
    assert attention.causal_left_padding(bidirectional) is None
    windowed = mask.clone()
    windowed[:, :, -1, -6] = False  # a sliding window drops an old key
    assert attention.causal_left_padding(windowed) is None
    assert attention.causal_left_padding(mask[:, :, -1:, :]) is None  # a decode step: one query


@pytest.mark.parametrize("groups", [1, 2])
def test_matches_transformers_sdpa_on_real_tokens(groups):
    module = Attention(groups)
    query, key, value = qkv(groups)
    mask = left_padded_mask(PADS, LENGTH)
    expected, _ = sdpa_attention_forward(module, query, key, value, mask)
    got, _ = attention.sdpa_unpadded_forward(module, query, key, value, mask)
    assert got.shape == expected.shape == (len(PADS), LENGTH, 4, 8)
    for row, pad in enumerate(PADS):
        torch.testing.assert_close(got[row, pad:], expected[row, pad:])


def test_other_masks_go_to_transformers_sdpa_unchanged():
    module = Attention(1)
    query, key, value = qkv(1)
    mask = left_padded_mask(PADS, LENGTH)
    mask[:, :, 8, 9] = True
    expected, _ = sdpa_attention_forward(module, query, key, value, mask)
    got, _ = attention.sdpa_unpadded_forward(module, query, key, value, mask)
    assert torch.equal(got, expected)


def test_is_the_cpu_default_and_takes_the_unpadded_path(monkeypatch):
    calls = []
    check = attention.causal_left_padding

    def spy(mask: torch.Tensor) -> list[int] | None:
        calls.append(check(mask))
        return calls[-1]

    monkeypatch.setattr(attention, "causal_left_padding", spy)
    backbone = HFBackbone(str(tiny_model_dir("qwen2_5_vl")), max_new_tokens=2, image_size=56, prefix_cache=False)
    assert backbone.model.config._attn_implementation == attention.NAME
    image = np.zeros((8, 8, 3), dtype=np.uint8)
    descriptions = ("a room", "a long corridor with a red ball and a grey door")  # prompts of two lengths
    observations = [{"head_rgb": image, "description": d} for d in descriptions]
    backbone.embed_batch(observations, ["go"] * 2, None, [["turn left"]] * 2)
    # One check per forward (the layers share the mask), and it found the left padding.
    assert len(calls) == 1 and calls[0] is not None and min(calls[0]) == 0 < max(calls[0])


@pytest.mark.parametrize("kind", KINDS)
def test_backbone_gives_the_same_steps_as_sdpa(kind):
    """Qwen's masks take the unpadded path, Gemma-3's (bidirectional image blocks) fall back: both match sdpa."""
    observations, instructions, contexts, names = batch()
    results = []
    for implementation in ("sdpa", attention.NAME):
        backbone = HFBackbone(
            str(tiny_model_dir(kind)), max_new_tokens=12, image_size=56, attn_implementation=implementation
        )
        results.append(backbone.act_and_embed(observations, instructions, contexts, names))
    (texts, embeddings), (texts_unpadded, embeddings_unpadded) = results
    assert texts_unpadded == texts
    torch.testing.assert_close(embeddings_unpadded, embeddings, atol=1e-5, rtol=1e-4)
