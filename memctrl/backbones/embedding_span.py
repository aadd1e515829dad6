"""The span of the prompt that ``HFBackbone``'s embedding (what μ reads) pools, and the pooling.

The embedding pools the hidden states at ``embedding_layer`` (HF's ``hidden_states`` index: 0 is the input
embeddings, -1 the final normed layer) over a span that starts at the prompt's first token. ``embedding_span``:

* ``"observation"`` (the paper's): up to the end of the current image's tokens: the chat template's opening, the
  episode text (system prompt, action list, instruction; the compact prompt: role and instruction), the
  observation's description and the image (prompts.py puts these first). Causal attention makes that span
  independent of the memory and the closing, so ``embed`` (which prefills only that span; it needs the episode's
  ``action_names`` for the full and EmbodiedBench prompts) and ``act_and_embed`` give the same embedding for the
  same ``(O_c, I)`` and action names.
* ``"context"``: up to the end of the memory block, which the prompt then places right after the current image
  (the compact prompt always does; the full one moves it there, ``prompts.action_messages(memory_first=True)``),
  so μ reads ``(O_c, I, c)`` and can tell what is already kept. The span's end is found by tokenizing the
  templated prompt up to the memory's last character (a second tokenization, no second forward).

EmbodiedBench's image-first prompt (``image_first=True``) has all its text after the image, so there the
``"observation"`` span ends after the image, at the end of the episode text and the observation's description
(:func:`span_ends`): still ``(O_c, I)``, and nothing that the memory changes.
"""

from __future__ import annotations

from typing import Any, Literal

import torch
from PIL import Image

from memctrl.backbones.prefix_cache import CachedBatch, leading_match
from memctrl.backbones.prompts import ChatPrompt


def context_ends(
    processor: Any,
    chats: list[ChatPrompt],
    texts: list[str],
    images: list[list[Image.Image]],
    attention_mask: torch.Tensor,
) -> torch.Tensor:
    """``(B,)`` positions, in the left-padded batch, of the token holding each memory block's last character
    (``embedding_span="context"``).

    The templated prompt (``texts``) is cut after the memory block (the text item right after the current image)
    and that prefix tokenized with the current image (``images``, one per row, as the processor is given it): its
    length, shifted by the row's left padding (``attention_mask``: ``(B, L)``), is the position.
    """
    prefixes = []
    for (messages, _), text in zip(chats, texts, strict=True):
        content = messages[0]["content"]
        memory = content[[item["type"] for item in content].index("image") + 1]["text"].strip()
        cut = text.find(memory)
        if cut < 0:
            raise RuntimeError(
                "the chat template dropped the memory block; embedding_span='context' needs it"
            )
        prefixes.append(text[: cut + len(memory)])
    prefix = processor(
        text=prefixes, images=images, padding=True, add_special_tokens=False, return_tensors="pt"
    )
    padding = attention_mask.shape[1] - attention_mask.sum(dim=1)  # (B,)
    device = attention_mask.device
    return (padding + prefix["attention_mask"].sum(dim=1).to(device) - 1).to(device)


def span_ends(
    processor: Any,
    texts: list[str],
    spans: list[str],
    images: list[list[Image.Image]],
    input_ids: torch.Tensor,
    attention_mask: torch.Tensor,
) -> torch.Tensor:
    """``(B,)`` positions, in the left-padded ``(B, L)`` batch, of each row's last token that lies wholly in its
    templated prompt (``texts``) up to the end of ``spans[i]`` (the image-first prompt's opening text).

    The prompt is cut after the span and tokenized with the current image (``images``, one per row); the span is
    the run of its leading tokens that equal the row's. A token the tokenizer merged across the span's end is left
    out, so the span is the same in any two prompts whose text after it starts alike
    (``eb_prompts.eb_embed_messages`` keeps the acting prompt's next sentence for that).
    """
    padding = attention_mask.shape[1] - attention_mask.sum(dim=1)  # (B,)
    ends = []
    for row, (text, span, row_images) in enumerate(zip(texts, spans, images, strict=True)):
        if (cut := text.find(span)) < 0:
            raise RuntimeError(
                "the chat template dropped the prompt's opening text, where the embedding ends"
            )
        alone = processor(text=[text[: cut + len(span)]], images=[row_images], add_special_tokens=False)
        same = leading_match(list(alone["input_ids"][0]), input_ids[row][attention_mask[row].bool()])
        ends.append(int(padding[row]) + same - 1)
    return torch.tensor(ends, device=attention_mask.device)


def pool_span(
    hidden: torch.Tensor,
    input_ids: torch.Tensor,
    attention_mask: torch.Tensor,
    image_token_id: int,
    pooling: Literal["last", "mean"],
    end: torch.Tensor | None = None,
    reused: CachedBatch | None = None,
) -> torch.Tensor:
    """Pool the ``(B, L - C, D)`` hidden states of the positions not taken from the cache (C = 0 without one)
    over each row's span: first real token .. ``end`` (``(B,)``; ``None``: the last current-image token). With
    a cache the span's prefix part comes from the cache entry's sum (mean pooling)."""
    positions = torch.arange(input_ids.shape[1], device=input_ids.device)  # (L,)
    is_image = input_ids == image_token_id  # (B, L)
    if not is_image.any(dim=1).all():
        raise RuntimeError(f"a prompt holds no image token (id {image_token_id}); the processor dropped it")
    if end is None:
        first_image = is_image.int().argmax(dim=1, keepdim=True)  # (B, 1)
        # The current image's run ends where the first non-image token after its start is.
        after = (positions >= first_image) & ~is_image
        end = torch.where(after.any(dim=1), after.int().argmax(dim=1) - 1, input_ids.shape[1] - 1)  # (B,)
    offset = reused.length if reused else 0
    if pooling == "last":
        return hidden[torch.arange(hidden.shape[0], device=hidden.device), end - offset]
    span = attention_mask.bool() & (positions <= end[:, None])  # (B, L)
    if reused is None:
        total, count = 0.0, 0
    else:  # the prefix's tokens are summed in its cache entry; take only the tokens after it here
        span &= positions >= reused.starts[:, None]
        total, count = reused.hidden_sums, reused.counts[:, None]
    span = span[:, offset:].unsqueeze(-1)  # (B, L - C, 1)
    return ((hidden.float() * span).sum(dim=1) + total) / (span.sum(dim=1) + count)  # float32, not bf16
