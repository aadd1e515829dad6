"""sdpa_unpadded: the same attention as transformers' SDPA, computed without the left padding of a batched prefill."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_hf_backbone import batch
from tiny_models import KINDS, tiny_model_dir
from transformers.integrations.sdpa_attention import sdpa_attention_forward
from transformers.masking_utils import (
    causal_mask_function,
    or_masks,
    sdpa_mask,
    sliding_window_causal_mask_function,
)

from memctrl.backbones import attention
from memctrl.backbones.hf import HFBackbone

PADS = [0, 3, 7]
LENGTH = 12
CACHED = 5  # a reused prefix's positions: row 2's pads run past them, so its first new query is a pad


class Attention(torch.nn.Module):
    """What transformers' attention functions read from their module."""

    def __init__(self, groups: int) -> None:
        super().__init__()
        self.num_key_value_groups = groups
        self.is_causal = True


def padding(pads: list[int], length: int = LENGTH) -> torch.Tensor:
    """The ``(B, L)`` 2-D attention mask of left-padded prompts."""
    return torch.arange(length)[None, :] >= torch.tensor(pads)[:, None]


def masks(cached: int, **kwargs) -> tuple[torch.Tensor | attention.LeftPadded | None, torch.Tensor]:
    """``unpadded_mask`` and the ``(B, 1, Q, L)`` mask transformers builds, for the last ``L - cached`` queries."""
    args = dict(
        batch_size=len(PADS), q_length=LENGTH - cached, kv_length=LENGTH, q_offset=cached,
        mask_function=causal_mask_function, attention_mask=padding(PADS),
    )  # fmt: skip
    args.update(kwargs)
    return attention.unpadded_mask(**args), sdpa_mask(**args, allow_is_causal_skip=False)


def qkv(groups: int, cached: int = 0, heads: int = 4, dim: int = 8) -> tuple[torch.Tensor, ...]:
    generator = torch.Generator().manual_seed(0)
    shape = (len(PADS), heads // groups, LENGTH, dim)
    query = torch.randn(len(PADS), heads, LENGTH - cached, dim, generator=generator)
    return query, torch.randn(shape, generator=generator), torch.randn(shape, generator=generator)


@pytest.mark.parametrize("cached", [0, CACHED])
def test_recognises_left_padding_from_the_2d_mask_and_nothing_else(cached):
    mask, expected = masks(cached)
    assert isinstance(mask, attention.LeftPadded) and mask.pads == PADS and mask.q_offset == cached
    assert torch.equal(mask.materialize(), expected)
    holes = padding(PADS)
    holes[0, 4] = False  # a pad inside a row's text
    for other in (
        dict(attention_mask=holes),
        dict(mask_function=sliding_window_causal_mask_function(4)),
        dict(mask_function=or_masks(causal_mask_function, lambda b, h, q, kv: kv == LENGTH - 1)),  # Gemma-3-like
        dict(q_length=1, q_offset=LENGTH - 1),  # a decode step: one query
    ):
        got, expected = masks(cached, **other)
        assert torch.equal(got, expected)
    assert masks(0, attention_mask=padding([0, 0, 0]))[0] is None  # no padding: sdpa's is_causal, as sdpa_mask
    unpadded, expected = masks(CACHED, attention_mask=None)  # one prompt: transformers passes no 2-D mask
    assert unpadded.pads == [0, 0, 0] and torch.equal(unpadded.materialize(), expected)


@pytest.mark.parametrize("cached", [0, CACHED])
@pytest.mark.parametrize("groups", [1, 2])
def test_matches_transformers_sdpa_on_real_tokens(groups, cached):
    module = Attention(groups)
    query, key, value = qkv(groups, cached)
    mask, full = masks(cached)
    expected, _ = sdpa_attention_forward(module, query, key, value, full)
    got, _ = attention.sdpa_unpadded_forward(module, query, key, value, mask)
    assert got.shape == expected.shape == (len(PADS), LENGTH - cached, 4, 8)
    for row, pad in enumerate(PADS):
        first = max(0, pad - cached)  # the row's first real query
        torch.testing.assert_close(got[row, first:], expected[row, first:])
        assert not got[row, :first].any()  # pad queries: zeros


def test_other_masks_and_calls_go_to_transformers_sdpa_unchanged():
    module = Attention(1)
    query, key, value = qkv(1)
    mask, full = masks(0)
    full[:, :, 8, 9] = True  # a 4-D mask is passed through as it is
    expected, _ = sdpa_attention_forward(module, query, key, value, full)
    got, _ = attention.sdpa_unpadded_forward(module, query, key, value, full)
    assert torch.equal(got, expected)
    expected, _ = sdpa_attention_forward(module, query, key, value, mask.materialize(), output_attentions=True)
    got, _ = attention.sdpa_unpadded_forward(module, query, key, value, mask, output_attentions=True)
    assert torch.equal(got, expected)


def spy_attention(monkeypatch) -> tuple[list[int], list[tuple[int, int]]]:
    """Record the query length of every 4-D mask ``sdpa_mask`` builds (``None``, sdpa's ``is_causal``, is not one)
    and the (queries, keys) of every per-row attention ``sdpa_unpadded`` runs."""
    built, rows = [], []
    build, row_attention = attention.sdpa_mask, attention._row_attention

    def spy_mask(**kwargs):
        mask = build(**kwargs)
        if mask is not None:
            built.append(kwargs["q_length"])
        return mask

    def spy_row(query, key, value, scaling):
        rows.append((query.shape[2], key.shape[2]))
        return row_attention(query, key, value, scaling)

    monkeypatch.setattr(attention, "sdpa_mask", spy_mask)
    monkeypatch.setattr(attention, "_row_attention", spy_row)
    return built, rows


def test_is_the_cpu_default_and_takes_the_unpadded_path(monkeypatch):
    built, rows = spy_attention(monkeypatch)
    backbone = HFBackbone(str(tiny_model_dir("qwen2_5_vl")), max_new_tokens=2, image_size=56, prefix_cache=False)
    assert backbone.model.config._attn_implementation == attention.NAME
    image = np.zeros((8, 8, 3), dtype=np.uint8)
    descriptions = ("a room", "a long corridor with a red ball and a grey door")  # prompts of two lengths
    observations = [{"head_rgb": image, "description": d} for d in descriptions]
    backbone.embed_batch(observations, ["go"] * 2, None, [["turn left"]] * 2)
    # The prefill built no 4-D mask and ran each row on its own real tokens, of two lengths.
    assert set(built) <= {1}  # sdpa_mask built only decode steps' masks
    assert len({keys for _, keys in rows}) == 2 and all(queries == keys for queries, keys in rows)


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
