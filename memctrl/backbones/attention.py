"""``sdpa_unpadded``: SDPA that drops each row's left padding in a batched prefill (the hf backbone's CPU default).

B left-padded prompts make the model build an explicit ``(B, 1, L, L)`` boolean mask, and with a mask torch's CPU
SDPA loses its causal kernel: it scores all L² query-key pairs (the causal kernel skips the half above the diagonal)
and converts the mask to float in every layer. On a CPU that made one batched prefill slower than B prompts one at a
time (``benchmarks/backbone_throughput.py``).

When a prefill's mask is exactly "causal over each row's real tokens" (left padding and nothing else; checked once
per mask, which every layer shares), this runs each row's attention on its real tokens with ``is_causal=True``, the
CPU analogue of FlashAttention-2's unpadded (varlen) path. It is the same attention, so the outputs at real positions
match transformers' SDPA to float rounding (tested). Any other mask (Gemma-3's bidirectional image blocks, sliding
windows), a decode step (one query), a prefill after a reused prompt prefix (``prefix_cache``: fewer queries than
keys) or an unmasked call goes to transformers' own SDPA unchanged. Every projection
and MLP still runs on the whole batch: only the attention kernel loops over rows.

Importing this module registers the name with transformers' ``AttentionInterface`` and ``AttentionMaskInterface``.
"""

from __future__ import annotations

import weakref

import torch
import torch.nn.functional as F
from transformers import AttentionInterface
from transformers.integrations.sdpa_attention import repeat_kv, sdpa_attention_forward
from transformers.masking_utils import AttentionMaskInterface, sdpa_mask

NAME = "sdpa_unpadded"

# The last mask checked and its per-row left padding (None: not causal-with-left-padding). Every layer of one
# forward receives the same mask object, so the O(B·L²) check runs once per forward, not once per layer.
_last_checked: tuple[weakref.ref | None, list[int] | None] = (None, None)


def causal_left_padding(mask: torch.Tensor) -> list[int] | None:
    """Each row's count of left pads if the ``(B, 1, L, L)`` boolean ``mask`` is causal over the tokens after them
    (query i attends key j iff pads ≤ j ≤ i), else None."""
    if mask.dtype != torch.bool or mask.dim() != 4 or mask.shape[1] != 1 or mask.shape[2] != mask.shape[3]:
        return None
    length = mask.shape[-1]
    pads = (~mask[:, 0, -1, :]).sum(dim=1)  # the last query attends every real key
    positions = torch.arange(length, device=mask.device)
    causal = positions[None, :] <= positions[:, None]  # (L, L): key j <= query i
    expected = causal[None] & (positions[None, None, :] >= pads[:, None, None])  # (B, L, L)
    return pads.tolist() if torch.equal(mask[:, 0], expected) else None


def _left_padding(mask: torch.Tensor) -> list[int] | None:
    global _last_checked
    ref, pads = _last_checked
    if ref is None or ref() is not mask:
        pads = causal_left_padding(mask)
        _last_checked = (weakref.ref(mask), pads)
    return pads


def sdpa_unpadded_forward(
    module: torch.nn.Module,
    query: torch.Tensor,
    key: torch.Tensor,
    value: torch.Tensor,
    attention_mask: torch.Tensor | None,
    dropout: float = 0.0,
    scaling: float | None = None,
    **kwargs,
) -> tuple[torch.Tensor, None]:
    """transformers' attention-function signature: ``query`` ``(B, H, L, d)``, ``key``/``value`` ``(B, H_kv, L, d)``;
    returns ``(B, L, H, d_v)``."""
    pads = None
    if (
        attention_mask is not None  # causal_left_padding checks the rest of the mask
        and query.shape[2] > 1
        and query.shape[2] == key.shape[2]
        and dropout == 0.0
        and kwargs.get("position_bias") is None
        and kwargs.get("softcap") is None
        and not kwargs.get("output_attentions", False)
    ):
        pads = _left_padding(attention_mask)
    if pads is None:
        return sdpa_attention_forward(
            module, query, key, value, attention_mask, dropout=dropout, scaling=scaling, **kwargs
        )
    groups = getattr(module, "num_key_value_groups", 1)
    key, value = repeat_kv(key, groups), repeat_kv(value, groups)
    batch, heads, length, _ = query.shape
    out = query.new_zeros(batch, heads, length, value.shape[-1])  # pad queries: zeros (nothing reads them)
    for row, pad in enumerate(pads):
        out[row : row + 1, :, pad:] = F.scaled_dot_product_attention(
            query[row : row + 1, :, pad:],
            key[row : row + 1, :, pad:],
            value[row : row + 1, :, pad:],
            is_causal=True,
            scale=scaling,
        )
    return out.transpose(1, 2).contiguous(), None


AttentionInterface.register(NAME, sdpa_unpadded_forward)
AttentionMaskInterface.register(NAME, sdpa_mask)  # the same boolean masks "sdpa" gets
