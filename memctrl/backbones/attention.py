"""``sdpa_unpadded``: SDPA that drops each row's left padding in a batched prefill (the hf backbone's CPU default).

B left-padded prompts make transformers build an explicit ``(B, 1, Q, K)`` boolean mask, and with a mask torch's CPU
SDPA loses its causal kernel: it scores all Q·K query-key pairs (the causal kernel skips the half above the diagonal)
and converts the mask to float in every layer. For an EB-ALFRED prompt at B = 8 the mask alone has 750 M elements.
On a CPU that made one batched prefill slower than B prompts one at a time (``benchmarks/backbone_throughput.py``).

So this name comes with its own mask function (:func:`unpadded_mask`). When the mask is plain causal attention over
each row's real tokens (a causal mask and a 2-D padding mask that is left padding and nothing else: checked on the
``(B, K)`` padding mask), it returns a :class:`LeftPadded` (the rows' pad counts) instead of building the 4-D mask,
and the attention runs each row on its real tokens: the CPU analogue of FlashAttention-2's unpadded (varlen) path.

* A full prefill (as many queries as keys): ``is_causal=True`` on the row's real tokens.
* A prefill after a reused prompt prefix (``prefix_cache``: the queries are the last Q of K positions): every query
  sees all the row's cached keys and its new keys causally. The two blocks run as two kernels, the cached one with
  no mask and the new one with ``is_causal=True``, and are combined by their log-sum-exps (FlashAttention's own
  split-KV merge), so no mask is built at all.

It is the same attention, so the outputs at real positions match transformers' SDPA to float rounding (tested); pad
queries get zeros (nothing reads them). Any other mask (Gemma-3's bidirectional image blocks, sliding windows), a
decode step (one query), or a :class:`LeftPadded` that meets a call this path does not cover (dropout, a position
bias, a softcap, a device other than the CPU) goes to transformers' own SDPA with the 4-D mask ``sdpa_mask`` builds.
Every projection and MLP still runs on the whole batch: only the attention kernel loops over rows.

Importing this module registers the name with transformers' ``AttentionInterface`` and ``AttentionMaskInterface``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from transformers import AttentionInterface
from transformers.integrations.sdpa_attention import repeat_kv, sdpa_attention_forward
from transformers.masking_utils import (
    AttentionMaskInterface,
    causal_mask_function,
    prepare_padding_mask,
    sdpa_mask,
)

NAME = "sdpa_unpadded"


@dataclass(eq=False)
class LeftPadded:
    """A causal mask over left-padded rows, unbuilt: query ``i`` (at position ``q_offset + i``) of row ``b`` attends
    key ``j`` iff ``pads[b] <= j <= q_offset + i``. ``mask_args`` are :func:`sdpa_mask`'s, for :meth:`materialize`."""

    pads: list[int]
    q_offset: int
    q_length: int
    kv_length: int
    mask_args: dict = field(repr=False)
    _mask: torch.Tensor | None = field(default=None, repr=False)

    def materialize(self) -> torch.Tensor:
        """The ``(B, 1, Q, K)`` boolean mask transformers' SDPA takes (built once; every layer shares it)."""
        if self._mask is None:
            self._mask = sdpa_mask(**self.mask_args, allow_is_causal_skip=False)
        return self._mask


def unpadded_mask(
    batch_size: int,
    q_length: int,
    kv_length: int,
    q_offset: int = 0,
    kv_offset: int = 0,
    mask_function=causal_mask_function,
    attention_mask: torch.Tensor | None = None,
    local_size: int | None = None,
    allow_is_causal_skip: bool = True,
    use_vmap: bool = False,
    **kwargs,
) -> torch.Tensor | LeftPadded | None:
    """``sdpa_mask``'s signature: a :class:`LeftPadded` for a causal prefill over left-padded rows, else what
    ``sdpa_mask`` returns."""
    args = dict(
        batch_size=batch_size, q_length=q_length, kv_length=kv_length, q_offset=q_offset, kv_offset=kv_offset,
        mask_function=mask_function, attention_mask=attention_mask, local_size=local_size, use_vmap=use_vmap,
        **kwargs,
    )  # fmt: skip
    if (
        mask_function is not causal_mask_function  # sliding windows, image blocks, packed sequences, overlays
        or use_vmap
        or local_size is not None
        or kv_offset != 0
        or q_length <= 1  # a decode step: its mask is small
        or q_offset + q_length != kv_length  # the queries are not the last positions
        or (attention_mask is not None and (attention_mask.dim() != 2 or attention_mask.shape[0] != batch_size))
    ):
        return sdpa_mask(**args, allow_is_causal_skip=allow_is_causal_skip)
    if attention_mask is None:  # no padding (one prompt; transformers drops an all-ones mask)
        padding = torch.ones(batch_size, kv_length, dtype=torch.bool)
    else:
        padding = prepare_padding_mask(attention_mask, kv_length, kv_offset)[:, :kv_length].bool()  # (B, K)
    pads = (~padding).sum(dim=1)
    left_padded = torch.arange(kv_length, device=padding.device)[None, :] >= pads[:, None]
    if not torch.equal(padding, left_padded) or (q_offset == 0 and not pads.any()):
        # holes or right padding; or no padding and no cache: sdpa_mask skips the mask for ``is_causal``
        return sdpa_mask(**args, allow_is_causal_skip=allow_is_causal_skip)
    return LeftPadded(pads.tolist(), q_offset, q_length, kv_length, args)


def _row_attention(
    query: torch.Tensor, key: torch.Tensor, value: torch.Tensor, scaling: float | None
) -> torch.Tensor:
    """One row's ``(1, H, Q, d)`` queries, the last ``Q`` of its ``K`` real positions, attending causally to its
    ``(1, H, K, d)`` keys and values (bottom-right aligned: every query sees the first ``K - Q`` keys)."""
    cached = key.shape[2] - query.shape[2]
    if cached == 0:
        return F.scaled_dot_product_attention(query, key, value, is_causal=True, scale=scaling)
    flash = torch.ops.aten._scaled_dot_product_flash_attention_for_cpu  # the kernel SDPA runs, with its log-sum-exp
    old, old_lse = flash(query, key[:, :, :cached], value[:, :, :cached], scale=scaling)
    new, new_lse = flash(query, key[:, :, cached:], value[:, :, cached:], is_causal=True, scale=scaling)
    top = torch.maximum(old_lse, new_lse)
    old_weight, new_weight = (old_lse - top).exp()[..., None], (new_lse - top).exp()[..., None]
    out = (old.float() * old_weight + new.float() * new_weight) / (old_weight + new_weight)
    return out.to(query.dtype)


def sdpa_unpadded_forward(
    module: torch.nn.Module,
    query: torch.Tensor,
    key: torch.Tensor,
    value: torch.Tensor,
    attention_mask: torch.Tensor | LeftPadded | None,
    dropout: float = 0.0,
    scaling: float | None = None,
    **kwargs,
) -> tuple[torch.Tensor, None]:
    """transformers' attention-function signature: ``query`` ``(B, H, Q, d)``, ``key``/``value`` ``(B, H_kv, K, d)``;
    returns ``(B, Q, H, d_v)``."""
    if not isinstance(attention_mask, LeftPadded):
        return sdpa_attention_forward(
            module, query, key, value, attention_mask, dropout=dropout, scaling=scaling, **kwargs
        )
    mask = attention_mask
    if (
        query.shape[2] != mask.q_length
        or key.shape[2] != mask.kv_length
        or query.device.type != "cpu"  # _row_attention's split-KV merge uses the CPU flash kernel
        or dropout != 0.0
        or kwargs.get("position_bias") is not None
        or kwargs.get("softcap") is not None
        or kwargs.get("output_attentions", False)
    ):
        return sdpa_attention_forward(
            module, query, key, value, mask.materialize(), dropout=dropout, scaling=scaling, **kwargs
        )
    groups = getattr(module, "num_key_value_groups", 1)
    key, value = repeat_kv(key, groups), repeat_kv(value, groups)
    out = query.new_zeros(*query.shape[:3], value.shape[-1])  # pad queries: zeros (nothing reads them)
    for row, pad in enumerate(mask.pads):
        first = max(0, pad - mask.q_offset)  # the row's first real query
        if first < mask.q_length:
            out[row : row + 1, :, first:] = _row_attention(
                query[row : row + 1, :, first:], key[row : row + 1, :, pad:], value[row : row + 1, :, pad:], scaling
            )
    return out.transpose(1, 2).contiguous(), None


AttentionInterface.register(NAME, sdpa_unpadded_forward)
AttentionMaskInterface.register(NAME, unpadded_mask)
