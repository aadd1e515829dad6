"""Reuse of an episode's prompt prefix: its KV cache is computed once and reused at every step (``prefix_cache``).

Every prompt of an episode opens with the same text (``prompts.episode_text``: the system prompt, the skills, the
action list and the instruction; for EB-ALFRED most of the prompt). ``HFBackbone`` with ``prefix_cache=True``
prefills that prefix once, keeps its KV (and, for mean pooling, the sum of its hidden states at the embedding
layer) in a :class:`PrefixCache`, and at each step hands ``generate`` a cache holding it, so only the rest of the
prompt is prefilled: transformers' "prefix caching" recipe (a prefilled ``DynamicCache`` given to ``generate``),
batched over B episodes.

Which tokens are the prefix: the templated prompt is tokenized once, as without reuse; the prefix is the longest
run of its leading ids that equals the tokenization of the episode text alone (:func:`prefix_lengths`). It is a
prefix of the prompt's ids by construction, so a BPE merge across the boundary only shortens it by a token or
two, and the same every step (the text after the boundary starts alike at every step).

Batching episodes whose prefixes differ in length, exactly. The batch stays the ordinary left-padded one,
``[pad_i | prefix_i | rest_i]`` (so masks, sliding windows and positions are those of a prompt without reuse:
Gemma-3's image-block masks and sliding windows and Qwen's M-RoPE with ``rope_deltas`` are computed by the model
as usual, over real tokens only). The cache covers the first ``C = L - max_i len(rest_i)`` positions: row i's
slots are its left pads and the first ``C - pad_i`` tokens of its prefix; the rest of its prefix (as many tokens
as its ``rest`` is shorter than the longest) is prefilled again with the step. That costs what left padding
costs anyway (every row computes ``max_i len(rest_i)`` positions), and no row ever attends to a pad inside its
text. ``sdpa_unpadded`` (attention.py) runs these forwards per row with no mask built: the row's cached keys
unmasked, its new tokens causal, its pads skipped. Attention is the same as without reuse up to float rounding
(tested: the same greedy tokens and embeddings, ``tests/test_prefix_cache.py``).

Memory: an entry holds the prefix's keys and values at every layer (for a 7B model in bf16, about 57 kB a token,
so a few hundred MB for an EB-ALFRED prefix), so the cache keeps the :data:`CAPACITY` most recently used prefixes.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from transformers import DynamicCache

CAPACITY = 32  # prefixes kept (least recently used dropped first): a few batches of episodes


@dataclass
class PrefixEntry:
    """One prefix's per-layer keys and values (``(H_kv, P, d)`` each) and its hidden states' ``(D,)`` float32
    sum at the embedding layer (what mean pooling adds for the prefix's P tokens)."""

    keys: list[torch.Tensor]
    values: list[torch.Tensor]
    hidden_sum: torch.Tensor


@dataclass
class CachedBatch:
    """What :meth:`PrefixCache.batch` gives a step: a ``DynamicCache`` of the first ``length`` positions, and per
    row the first position (in the padded batch) after its prefix, ``(B,)``, with the prefix's pooled sum
    ``(B, D)`` and token count ``(B,)``."""

    cache: DynamicCache
    length: int
    starts: torch.Tensor
    hidden_sums: torch.Tensor
    counts: torch.Tensor


def lead_texts(texts: Sequence[str], leads: Sequence[str]) -> list[str]:
    """Each templated prompt up to the end of its episode lead (found stripped: Gemma's template trims items)."""
    cuts = []
    for text, lead in zip(texts, leads, strict=True):
        lead = lead.strip()
        if (start := text.find(lead)) < 0:
            raise RuntimeError(
                "the chat template dropped the prompt's opening text, so no prefix can be reused; set "
                "backbone.prefix_cache=false"
            )
        cuts.append(text[: start + len(lead)])
    return cuts


def prefix_lengths(
    tokenizer, prefix_texts: Sequence[str], input_ids: torch.Tensor, attention_mask: torch.Tensor
) -> list[int]:
    """Per row, how many leading real tokens of the left-padded ``(B, L)`` batch equal ``prefix_texts[i]``
    tokenized alone (special tokens in the text are matched, none added)."""
    lengths = []
    for text, ids, mask in zip(prefix_texts, input_ids, attention_mask, strict=True):
        real = ids[mask.bool()]
        same = leading_match(tokenizer(text, add_special_tokens=False)["input_ids"], real)
        lengths.append(min(same, len(real) - 1))  # the prompt's last token is always prefilled (its logits)
    return lengths


def leading_match(alone: Sequence[int], real: torch.Tensor) -> int:
    """How many leading ids of ``alone`` (a text tokenized by itself) equal those of ``real`` (a row's real ids)."""
    alone = torch.as_tensor(alone, dtype=real.dtype)
    n = min(len(alone), len(real))
    differ = (alone[:n] != real[:n].cpu()).nonzero()  # the first position where they part
    return int(differ[0]) if len(differ) else n


class PrefixCache:
    """An LRU of prompt prefixes' KV, keyed by their token ids.

    Args:
        model: the frozen ``...ForConditionalGeneration`` model.
        tokenizer: its tokenizer (to find each prompt's prefix, :func:`prefix_lengths`).
        embedding_layer: the ``hidden_states`` index the embedding pools.

    Keyword Args:
        capacity: prefixes kept.

    Attributes:
        prefilled: prefix tokens prefilled so far (each prefix once, until it is dropped).
        hits / misses: rows served from the cache / rows whose prefix was prefilled.
    """

    def __init__(
        self, model: torch.nn.Module, tokenizer, embedding_layer: int, *, capacity: int = CAPACITY
    ) -> None:
        self.model = model
        self.tokenizer = tokenizer
        self.embedding_layer = embedding_layer
        self.capacity = capacity
        self.entries: OrderedDict[tuple[int, ...], PrefixEntry] = OrderedDict()
        # Each lead text's ids alone: an episode's lead is the same text at every step, and tokenizing it again
        # (about 9,700 tokens for EB-ALFRED's) cost as much as tokenizing the whole batch.
        self._lead_ids: OrderedDict[str, list[int]] = OrderedDict()
        self.prefilled = self.hits = self.misses = 0

    def __len__(self) -> int:
        return len(self.entries)

    def entry(self, ids: Sequence[int]) -> PrefixEntry:
        """The cached prefix ``ids``, prefilled (alone, no padding: plain text positions) on a miss."""
        key = tuple(ids)
        if key in self.entries:
            self.entries.move_to_end(key)
            self.hits += 1
            return self.entries[key]
        tokens = torch.tensor([key], device=self.model.device)  # (1, P)
        with torch.inference_mode():
            # A config-less DynamicCache keeps every position at every layer (sliding layers too), so any later
            # step can take as many of the prefix's positions as its layout needs.
            out = self.model(
                input_ids=tokens, cache=DynamicCache(), use_cache=True, output_hidden_states=True
            )
        entry = PrefixEntry(
            keys=[layer.keys[0] for layer in out.cache.layers],
            values=[layer.values[0] for layer in out.cache.layers],
            hidden_sum=out.hidden_states[self.embedding_layer][0].float().sum(dim=0),
        )
        self.entries[key] = entry
        self.prefilled += len(key)
        self.misses += 1
        while len(self.entries) > self.capacity:
            self.entries.popitem(last=False)
        return entry

    def _tokenize_lead(self, text: str, **kwargs: Any) -> dict[str, list[int]]:
        """``tokenizer(text, add_special_tokens=False)``, remembered for the last ``capacity`` lead texts."""
        if text in self._lead_ids:
            self._lead_ids.move_to_end(text)
        else:
            self._lead_ids[text] = self.tokenizer(text, add_special_tokens=False)["input_ids"]
            while len(self._lead_ids) > self.capacity:
                self._lead_ids.popitem(last=False)
        return {"input_ids": self._lead_ids[text]}

    def batch(
        self,
        texts: Sequence[str],
        leads: Sequence[str],
        input_ids: torch.Tensor,
        attention_mask: torch.Tensor,
    ) -> CachedBatch | None:
        """The cache for the left-padded ``(B, L)`` batch of templated prompts ``texts`` whose row i opens with
        the episode text ``leads[i]``; ``None`` when no position can be taken from the cache (a row with no
        prefix has the longest rest).
        """
        lengths = prefix_lengths(self._tokenize_lead, lead_texts(texts, leads), input_ids, attention_mask)
        total = input_ids.shape[1]
        real = attention_mask.sum(dim=1).tolist()  # (B,)
        pads = [total - n for n in real]
        length = total - max(n - p for n, p in zip(real, lengths, strict=True))  # C: the cached positions
        if length <= 0:
            return None
        entries = [
            self.entry(ids[pad : pad + n].tolist()) if n else None
            for ids, pad, n in zip(input_ids, pads, lengths, strict=True)
        ]
        cache = DynamicCache()
        some = next(e for e in entries if e is not None)  # any cached prefix: the layers' shapes and dtype
        for layer in range(len(some.keys)):
            template = some.keys[layer]  # (H_kv, P, d)
            keys, values = [], []
            for row, entry in enumerate(entries):
                taken = max(0, length - pads[row])  # prefix tokens in the cached positions (the rest: prefilled)
                key = template.new_zeros(template.shape[0], length, template.shape[2])  # pads: masked out
                value = key.clone()
                if taken:
                    key[:, length - taken :] = entry.keys[layer][:, :taken]
                    value[:, length - taken :] = entry.values[layer][:, :taken]
                keys.append(key)
                values.append(value)
            cache.update(torch.stack(keys), torch.stack(values), layer)  # (B, H_kv, C, d)
        sums = torch.stack([e.hidden_sum if e is not None else torch.zeros_like(some.hidden_sum)
                            for e in entries])  # fmt: skip
        return CachedBatch(
            cache=cache,
            length=length,
            starts=torch.tensor([p + n for p, n in zip(pads, lengths, strict=True)], device=input_ids.device),
            hidden_sums=sums,
            counts=torch.tensor(list(lengths), device=input_ids.device),
        )
