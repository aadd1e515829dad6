"""Any Hugging Face image-text-to-text MLLM as the frozen agent M (Qwen2.5-VL, Qwen2-VL, Gemma-3, ...).

One env step costs one prefill. ``act_and_embed`` renders B per-episode chats (prompts.py), left-pads them into
one batch and runs ``generate`` for one token with ``output_hidden_states=[embedding_layer]``: that call is a
single forward over the prompts, and the one layer of hidden states it keeps (transformers 5 selects by index)
gives the embedding μ reads. A second ``generate`` continues from that call's KV cache (``cache=``, the full
sequences as ``input_ids``), so its first forward sees only the new token.
Letting ``generate`` do the prefill, rather than calling the model by hand, keeps each family's own position ids
(Qwen's 3-D M-RoPE with ``rope_deltas``; left-padding-aware positions for Gemma-3) and masks (Gemma-3's
bidirectional attention over image tokens): the two calls produce exactly the tokens a single ``generate`` does
(tested). Only the first call returns hidden states, so decode steps keep none.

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

``prompt`` picks the prompt style (prompts.py: ``"full"``, EmbodiedBench's; ``"compact"``, a short one for small
models) and ``describe_observation=False`` leaves the current observation's text description out, so the agent
has only the image for what it sees now.

``prefix_cache=True`` computes the episode text's KV once per episode and reuses it at every step
(prefix_cache.py): the same tokens and embeddings, with only the rest of the prompt prefilled. ``prompt_tokens``
counts the tokens actually prefilled (each prefix once), ``prompt_tokens_presented`` every prompt token.

Decoding is greedy (EmbodiedBench runs local models at temperature 0), so batched and one-at-a-time calls give
the same responses up to floating-point ties.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from PIL import Image
from transformers import (
    AttentionInterface,
    AutoConfig,
    AutoModelForImageTextToText,
    AutoProcessor,
    GenerationConfig,
)
from transformers.models.auto.modeling_auto import MODEL_FOR_IMAGE_TEXT_TO_TEXT_MAPPING_NAMES

from memctrl.backbones import attention, prompts
from memctrl.backbones.decoding import parse_yes_no
from memctrl.backbones.eb_prompts import EB_PROMPT_ENVS, eb_action_messages, eb_embed_messages
from memctrl.backbones.prefix_cache import CachedBatch, PrefixCache
from memctrl.memory import MemoryEntry

DTYPES: dict[str, torch.dtype | str] = {
    "auto": "auto",  # the checkpoint's own dtype
    "float32": torch.float32,
    "bfloat16": torch.bfloat16,
    "float16": torch.float16,
}
POOLINGS = ("last", "mean")
EMBEDDING_SPANS = ("observation", "context")
# The constructor's keyword arguments, i.e. the keys a ``backbone:`` block may set for kind "hf".
HF_KEYS = (
    "model",
    "dtype",
    "device",
    "attn_implementation",
    "trust_remote_code",
    "embedding_layer",
    "pooling",
    "max_new_tokens",
    "context_images",
    "image_size",
    "prompt",
    "describe_observation",
    "embedding_span",
    "prefix_cache",
)
PROMPTS = (*prompts.PROMPT_STYLES, *EB_PROMPT_ENVS)
KEEP_MAX_NEW_TOKENS = 8  # the μ_Simple answer is one word; a chat model may add a period or "Yes, because"


class HFBackbone:
    """A frozen Hugging Face MLLM implementing the ``Backbone`` protocol.

    Args:
        model: a hub id (``"Qwen/Qwen2.5-VL-7B-Instruct"``) or a local ``save_pretrained`` directory.

    Keyword Args:
        dtype: ``"auto"`` (the checkpoint's), ``"float32"``, ``"bfloat16"`` or ``"float16"``.
        device: where the model runs (``"cpu"``, ``"cuda"``, ``"cuda:1"``).
        attn_implementation: passed to ``from_pretrained`` (``"sdpa"``, ``"eager"``, ``"flash_attention_2"``,
            ``"sdpa_unpadded"``). ``None``: ``"sdpa_unpadded"`` (attention.py: SDPA without the left padding of a
            batched prefill) on a CPU, transformers' own choice on any other device.
        trust_remote_code: allow a checkpoint's own Python code. Off unless turned on.
        embedding_layer: which entry of ``hidden_states`` the embedding pools (0 = input embeddings, -1 = last).
        pooling: ``"last"`` (the current image's last token) or ``"mean"`` (every token up to it).
        max_new_tokens: the most tokens one response may have.
        context_images: also show the images of the last k kept observations; 0 shows none.
        image_size: observations' ``head_rgb`` (any size) are resized to ``image_size × image_size`` pixels before
            the processor sees them.
        prompt: ``"full"`` (EmbodiedBench's prompt shape), ``"compact"`` (a short one, ``prompts.compact_messages``),
            ``"lean"`` (compact less its constant lines: for agents trained on it, ``memctrl.agent``)
            or ``"eb_alfred"`` / ``"eb_habitat"`` (EmbodiedBench's own text for that simulator, with its in-context
            examples: ``eb_prompts.eb_action_messages``).
        describe_observation: put the current observation's text description in the prompt; ``False`` leaves
            only its image.
        embedding_span: ``"observation"`` pools up to the current image (``(O_c, I)``, the paper's), ``"context"``
            up to the end of the memory (``(O_c, I, c)``); both from the one prefill.
        prefix_cache: reuse each episode's prompt prefix KV across its steps (prefix_cache.py); the same outputs.

    Examples:
        >>> backbone = HFBackbone("/models/Qwen2.5-VL-7B-Instruct", dtype="bfloat16", device="cuda")  # doctest: +SKIP
        >>> texts, emb = backbone.act_and_embed(observations, instructions, contexts, action_names)  # doctest: +SKIP
        >>> emb.shape == (len(observations), backbone.embedding_dim)  # doctest: +SKIP
        True
    """

    def __init__(
        self,
        model: str,
        *,
        dtype: str = "auto",
        device: str = "cpu",
        attn_implementation: str | None = None,
        trust_remote_code: bool = False,
        embedding_layer: int = -1,
        pooling: Literal["last", "mean"] = "last",
        max_new_tokens: int = 512,
        context_images: int = 0,
        image_size: int = 448,
        prompt: Literal["full", "compact", "lean"] = "full",
        describe_observation: bool = True,
        embedding_span: Literal["observation", "context"] = "observation",
        prefix_cache: bool = True,
    ) -> None:
        if dtype not in DTYPES:
            raise ValueError(f"dtype {dtype!r} is not supported; valid: {sorted(DTYPES)}")
        if pooling not in POOLINGS:
            raise ValueError(f"pooling {pooling!r} is not supported; valid: {POOLINGS}")
        for name, value, least in (
            ("max_new_tokens", max_new_tokens, 1),
            ("context_images", context_images, 0),
        ):
            if value < least:
                raise ValueError(f"{name} must be >= {least}, got {value}")
        if prompt not in PROMPTS:
            raise ValueError(f"prompt {prompt!r} is not supported; valid: {PROMPTS}")
        if prompt in EB_PROMPT_ENVS and embedding_span != "observation":
            raise ValueError(f"prompt={prompt!r} keeps EmbodiedBench's layout: it needs embedding_span='observation'")
        if embedding_span not in EMBEDDING_SPANS:
            raise ValueError(f"embedding_span {embedding_span!r} is not supported; valid: {EMBEDDING_SPANS}")
        if prompt in prompts.COMPACT_STYLES and context_images:
            raise ValueError(f"context_images needs prompt='full'; the {prompt} prompt shows no context images")
        if image_size < 1:
            raise ValueError(f"image_size must be a positive number of pixels, got {image_size}")
        # transformers' attention functions, with attention.py's sdpa_unpadded among them
        attentions = sorted(["eager", *AttentionInterface().valid_keys()])
        if attn_implementation not in (None, *attentions) and "/" not in attn_implementation:
            raise ValueError(
                f"attn_implementation {attn_implementation!r} is not supported; valid: null (sdpa_unpadded on a CPU, "
                f"transformers' choice elsewhere), {attentions}, or a kernels hub repo id"
            )
        self.name = model
        self.pooling = pooling
        self.max_new_tokens = max_new_tokens
        self.context_images = context_images
        self.image_size = image_size
        self.prompt = prompt
        # EmbodiedBench's prompts are laid out as the full one (episode text first, then the header and image) and
        # ask the keep question in the full style.
        self._style = "full" if prompt in EB_PROMPT_ENVS else prompt
        self.prompt_tokens = 0  # prompt tokens prefilled so far (padding excluded): what memory costs in compute
        self.prompt_tokens_presented = 0  # prompt tokens in the prompts, prefilled or taken from the prefix cache
        self.describe_observation = describe_observation
        self.embedding_span = embedding_span

        config = _load_config(model, trust_remote_code)
        _check_image_text_to_text(model, config, trust_remote_code)
        text_config = config.get_text_config()
        self.embedding_dim: int = text_config.hidden_size
        self.embeds_context = embedding_span == "context"  # else the pooled prefix precedes the context
        self.embeds_action = False  # ... and the response
        num_states = text_config.num_hidden_layers + 1
        if not -num_states <= embedding_layer < num_states:
            raise ValueError(
                f"embedding_layer {embedding_layer} is out of range for {model!r}, whose hidden_states has "
                f"{num_states} entries; valid: {-num_states} .. {num_states - 1}"
            )
        self.embedding_layer = embedding_layer

        self.processor = AutoProcessor.from_pretrained(model, trust_remote_code=trust_remote_code)
        # Decoder-only batches pad on the left, so every row's last position is its last prompt token.
        self.processor.tokenizer.padding_side = "left"
        if attn_implementation is None and torch.device(device).type == "cpu":
            attn_implementation = attention.NAME
        self.model = AutoModelForImageTextToText.from_pretrained(
            model,
            config=config,
            dtype=DTYPES[dtype],
            attn_implementation=attn_implementation,
            trust_remote_code=trust_remote_code,
        ).to(device)
        # Frozen: no gradients, no dropout; every forward below also runs under inference_mode.
        self.model.requires_grad_(False).eval()
        self.image_token_id: int = config.image_token_id
        generation = self.model.generation_config
        eos = (
            generation.eos_token_id
            if generation.eos_token_id is not None
            else self.processor.tokenizer.eos_token_id
        )
        self._eos_ids = [eos] if isinstance(eos, int) else list(eos)
        pad = generation.pad_token_id
        if pad is None:
            pad = self.processor.tokenizer.pad_token_id
        self._pad_id = pad if pad is not None else self._eos_ids[0]
        self.prefix_cache = (
            PrefixCache(self.model, self.processor.tokenizer, embedding_layer) if prefix_cache else None
        )

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any]) -> HFBackbone:
        """Build from a ``backbone:`` config block (a dict or an OmegaConf node).

        ``kind`` may be present and must be ``"hf"``; every other key must be a constructor argument
        (``configs/backbone/hf.yaml`` holds each of them).
        """
        params = dict(cfg)
        kind = params.pop("kind", "hf")
        if kind != "hf":
            raise ValueError(f"HFBackbone.from_config got backbone.kind={kind!r}; it builds kind 'hf' only")
        if unknown := sorted(set(params) - set(HF_KEYS)):
            raise ValueError(
                f"unknown backbone keys {unknown} for kind 'hf'; valid: {sorted({'kind', *HF_KEYS})}"
            )
        if not params.get("model"):
            raise ValueError("backbone.model is required for kind 'hf': a hub id or a local directory")
        return cls(**params)

    # --- the Backbone protocol -------------------------------------------------------------------------------

    def embed(
        self,
        observation: dict[str, Any],
        instruction: str,
        context: Sequence[MemoryEntry] = (),
        action: str | None = None,
        *,
        action_names: Sequence[str] | None = None,
    ) -> torch.Tensor:
        """The ``(D,)`` embedding of one observation under one instruction (one prefill, no generation). It is
        pooled over the prompt's prefix (episode text, header and current image, plus the memory with
        ``embedding_span="context"``), which precedes the response, so ``action`` never changes it and
        ``context`` only with ``embedding_span="context"`` (``embeds_context``; EmbodiedBench's prompts read
        whether it is empty). ``action_names`` (the episode's) are required except for the compact prompt."""
        names = None if action_names is None else [action_names]
        return self.embed_batch([observation], [instruction], [context], names)[0]

    def embed_batch(
        self,
        observations: Sequence[dict[str, Any]],
        instructions: Sequence[str],
        contexts: Sequence[Sequence[MemoryEntry]] | None = None,
        action_names: Sequence[Sequence[str]] | None = None,
    ) -> torch.Tensor:
        """``(B, D)`` embeddings, equal to those ``act_and_embed`` gives for the same observations, instructions
        and action names (and contexts, which only ``embedding_span="context"`` reads)."""
        if contexts is None:
            contexts = [()] * len(observations)
        if action_names is None:
            action_names = [None] * len(observations)
        rows = zip(observations, instructions, contexts, action_names, strict=True)
        if self.prompt in EB_PROMPT_ENVS:
            chats = [eb_embed_messages(obs, instr, ctx, names, env=self.prompt) for obs, instr, ctx, names in rows]
        else:
            chats = [
                prompts.embed_messages(
                    obs, instr, list(ctx) if self.embeds_context else None, action_names=names, style=self._style,
                    describe_observation=self.describe_observation,
                )
                for obs, instr, ctx, names in rows
            ]  # fmt: skip
        return self._run(chats, instructions, max_new_tokens=0)[1]

    def act(
        self,
        observation: dict[str, Any],
        instruction: str,
        context: Sequence[MemoryEntry],
        action_names: Sequence[str],
    ) -> str:
        """The raw response (EmbodiedBench JSON) for one episode; decode it with ``decode_plan``."""
        return self.act_and_embed([observation], [instruction], [context], [action_names])[0][0]

    def act_and_embed(
        self,
        observations: Sequence[dict[str, Any]],
        instructions: Sequence[str],
        contexts: Sequence[Sequence[MemoryEntry]],
        action_names: Sequence[Sequence[str]],
    ) -> tuple[list[str], torch.Tensor]:
        """Responses for B episodes and their ``(B, D)`` float32 CPU embeddings, from one batched prefill.

        Args:
            observations: each episode's current observation (``head_rgb`` uint8 ``H×W×3``, ``description``).
            instructions: each episode's instruction.
            contexts: each episode's memory context (``MemoryBank.context()``), oldest first.
            action_names: each episode's action names (ids are positions).
        """
        if not len(observations) == len(instructions) == len(contexts) == len(action_names):
            raise ValueError(
                f"batch sizes differ: {len(observations)} observations, {len(instructions)} instructions, "
                f"{len(contexts)} contexts, {len(action_names)} action lists"
            )
        rows = zip(observations, instructions, contexts, action_names, strict=True)
        if self.prompt in EB_PROMPT_ENVS:
            chats = [eb_action_messages(obs, instr, ctx, names, env=self.prompt, context_images=self.context_images)
                     for obs, instr, ctx, names in rows]  # fmt: skip
        else:
            chats = [
                prompts.action_messages(obs, instr, ctx, names, context_images=self.context_images, style=self.prompt,
                                        describe_observation=self.describe_observation,
                                        memory_first=self.embeds_context)  # fmt: skip
                for obs, instr, ctx, names in rows
            ]
        return self._run(chats, instructions, max_new_tokens=self.max_new_tokens)

    def should_keep(
        self, observation: dict[str, Any], instruction: str, context: Sequence[MemoryEntry]
    ) -> bool:
        """μ_Simple: the MLLM's own yes/no on storing the observation; an answer that is neither keeps nothing."""
        return self.should_keep_batch([observation], [instruction], [context])[0]

    def should_keep_batch(
        self,
        observations: Sequence[dict[str, Any]],
        instructions: Sequence[str],
        contexts: Sequence[Sequence[MemoryEntry]],
    ) -> list[bool]:
        """:meth:`should_keep` for B episodes in one batched prefill and generate.

        An unreadable answer is ``False`` (b = 0), so a model that cannot follow the question degrades to the
        ``none`` gate, not to ``complete``.
        """
        chats = [
            prompts.keep_messages(
                obs, instr, ctx, style=self._style, describe_observation=self.describe_observation
            )
            for obs, instr, ctx in zip(observations, instructions, contexts, strict=True)
        ]
        texts, _ = self._run(chats, instructions, max_new_tokens=KEEP_MAX_NEW_TOKENS, pool=False)
        return [parse_yes_no(text) is True for text in texts]

    def reseed(self, seed: int) -> None:
        """Nothing to restart: decoding is greedy, so the agent draws no random numbers."""

    # --- one prefill, then generation from its cache -----------------------------------------------------------

    def _run(
        self,
        chats: list[prompts.ChatPrompt],
        instructions: Sequence[str],
        max_new_tokens: int,
        *,
        pool: bool = True,
    ) -> tuple[list[str], torch.Tensor]:
        """Responses of up to ``max_new_tokens`` tokens (0: none) and the ``(B, D)`` embeddings (``pool=False``:
        the keep question, whose span the embedding span does not describe, pools the current image)."""
        texts = self._template(chats)
        inputs = self._encode(chats, texts)
        ends = self._context_ends(chats, texts, inputs) if pool and self.embeds_context else None
        prompt_len = inputs["input_ids"].shape[1]
        reused = self._cached_prefixes(chats, instructions, texts, inputs)
        mask = inputs["attention_mask"]
        self.prompt_tokens_presented += int(mask.sum())
        self.prompt_tokens += int(mask[:, reused.length :].sum()) if reused else int(mask.sum())
        with torch.inference_mode():
            prefill = self.model.generate(
                **inputs,
                **({"cache": reused.cache} if reused else {}),
                generation_config=self._generation_config(1, prefill=True),
            )
            # (B, L - C, D): the hidden states at embedding_layer of the positions not taken from the cache.
            hidden = prefill.hidden_states[0][self.embedding_layer]
            pooled = self._pool(hidden, inputs["input_ids"], mask, ends, reused)  # (B, D)
            sequences, cache = prefill.sequences, prefill.cache  # (B, L + 1): the prompt and token 1
            del prefill, hidden  # free the (B, L, D) hidden states before decoding
            tokens = sequences[:, prompt_len:]  # (B, 1)
            if max_new_tokens > 1 and not self._ended(tokens).all():
                rest = self.model.generate(
                    input_ids=sequences,
                    attention_mask=torch.cat([mask, mask.new_ones(mask.shape[0], 1)], dim=1),
                    cache=cache,
                    generation_config=self._generation_config(max_new_tokens - 1),
                )
                tokens = rest[:, prompt_len:]  # (B, T)
        texts = [self._decode(row) for row in tokens] if max_new_tokens else [""] * len(chats)
        # Cloned outside inference mode: callers store it and feed it to the head under autograd.
        return texts, pooled.to(device="cpu", dtype=torch.float32).clone()

    def _cached_prefixes(
        self, chats: list[prompts.ChatPrompt], instructions: Sequence[str], texts: list[str], inputs
    ) -> CachedBatch | None:
        """The prefix cache for this batch (None without ``prefix_cache``); counts the prefixes prefilled."""
        if self.prefix_cache is None:
            return None
        leads = [prompts.episode_lead(messages, instruction, self._style)
                 for (messages, _), instruction in zip(chats, instructions, strict=True)]  # fmt: skip
        before = self.prefix_cache.prefilled
        reused = self.prefix_cache.batch(texts, leads, inputs["input_ids"], inputs["attention_mask"])
        self.prompt_tokens += self.prefix_cache.prefilled - before
        return reused

    def _template(self, chats: list[prompts.ChatPrompt]) -> list[str]:
        return [
            self.processor.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
            for messages, _ in chats
        ]

    def _encode(
        self, chats: list[prompts.ChatPrompt], texts: list[str] | None = None
    ) -> dict[str, torch.Tensor]:
        texts = self._template(chats) if texts is None else texts
        images = [[self._image(array) for array in arrays] for _, arrays in chats]
        # The chat template already holds the BOS/special tokens (Gemma's tokenizer would add a second BOS).
        batch = self.processor(
            text=texts, images=images, padding=True, add_special_tokens=False, return_tensors="pt"
        )
        device, dtype = self.model.device, self.model.dtype
        return {k: v.to(device, dtype) if v.is_floating_point() else v.to(device) for k, v in batch.items()}

    def _context_ends(
        self, chats: list[prompts.ChatPrompt], texts: list[str], inputs: dict[str, torch.Tensor]
    ) -> torch.Tensor:
        """``(B,)`` positions, in the left-padded batch, of the token holding each memory block's last character.

        The templated prompt is cut after the memory block (the text item right after the current image) and that
        prefix tokenized with the current image: its length, shifted by the row's left padding, is the position.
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
        images = [[self._image(arrays[0])] for _, arrays in chats]
        prefix = self.processor(
            text=prefixes, images=images, padding=True, add_special_tokens=False, return_tensors="pt"
        )
        mask = inputs["attention_mask"]
        padding = mask.shape[1] - mask.sum(dim=1)  # (B,)
        return (padding + prefix["attention_mask"].sum(dim=1).to(mask.device) - 1).to(mask.device)

    def _image(self, array: np.ndarray) -> Image.Image:
        return resize_image(array, self.image_size)

    def _generation_config(self, max_new_tokens: int, *, prefill: bool = False) -> GenerationConfig:
        # Pure greedy: neutral sampling knobs (so the hub's temperature / top_p / repetition_penalty do not apply).
        return GenerationConfig(
            max_new_tokens=max_new_tokens,
            do_sample=False,
            num_beams=1,
            temperature=1.0,
            top_p=1.0,
            top_k=50,
            repetition_penalty=1.0,
            eos_token_id=self._eos_ids,
            pad_token_id=self._pad_id,
            # transformers 5 keeps only the selected layers (a list: layer 0 must not read as False).
            output_hidden_states=[self.embedding_layer] if prefill else False,
            return_dict_in_generate=prefill,
        )

    def _pool(
        self,
        hidden: torch.Tensor,
        input_ids: torch.Tensor,
        attention_mask: torch.Tensor,
        end: torch.Tensor | None = None,
        reused: CachedBatch | None = None,
    ) -> torch.Tensor:
        """Pool the ``(B, L - C, D)`` hidden states of the positions not taken from the cache (C = 0 without one)
        over each row's span: first real token .. ``end`` (``(B,)``; ``None``: the last current-image token). With
        a cache the span's prefix part comes from the cache entry's sum (mean pooling)."""
        positions = torch.arange(input_ids.shape[1], device=input_ids.device)  # (L,)
        is_image = input_ids == self.image_token_id  # (B, L)
        if not is_image.any(dim=1).all():
            raise RuntimeError(
                f"a prompt holds no image token (id {self.image_token_id}); the processor dropped it"
            )
        if end is None:
            first_image = is_image.int().argmax(dim=1, keepdim=True)  # (B, 1)
            # The current image's run ends where the first non-image token after its start is.
            after = (positions >= first_image) & ~is_image
            end = torch.where(after.any(dim=1), after.int().argmax(dim=1) - 1, input_ids.shape[1] - 1)  # (B,)
        offset = reused.length if reused else 0
        if self.pooling == "last":
            return hidden[torch.arange(hidden.shape[0], device=hidden.device), end - offset]
        span = attention_mask.bool() & (positions <= end[:, None])  # (B, L)
        if reused is None:
            total, count = 0.0, 0
        else:  # the prefix's tokens are summed in its cache entry; take only the tokens after it here
            span &= positions >= reused.starts[:, None]
            total, count = reused.hidden_sums, reused.counts[:, None]
        span = span[:, offset:].unsqueeze(-1)  # (B, L - C, 1)
        return ((hidden.float() * span).sum(dim=1) + total) / (span.sum(dim=1) + count)  # float32, not bf16

    def _ended(self, tokens: torch.Tensor) -> torch.Tensor:
        return torch.isin(tokens, torch.tensor(self._eos_ids, device=tokens.device)).any(dim=1)

    def _decode(self, row: torch.Tensor) -> str:
        ends = torch.isin(row, torch.tensor(self._eos_ids, device=row.device)).nonzero()
        row = row[: int(ends[0])] if len(ends) else row
        return self.processor.tokenizer.decode(row, skip_special_tokens=True)


def resize_image(array: np.ndarray, size: int) -> Image.Image:
    """An observation's ``head_rgb`` as the ``size × size`` PIL image the processor is given (bilinear)."""
    array = np.asarray(array)
    if array.dtype != np.uint8 or array.ndim != 3 or array.shape[2] != 3:
        raise ValueError(
            f"observation['head_rgb'] must be a uint8 H×W×3 array, got {array.dtype} {array.shape} "
            f"(the hf backbone sees pixels: render the env, e.g. env.render=true)"
        )
    return Image.fromarray(array).resize((size, size), Image.Resampling.BILINEAR)


def _load_config(model: str, trust_remote_code: bool):
    try:
        return AutoConfig.from_pretrained(model, trust_remote_code=trust_remote_code)
    except (OSError, ValueError) as err:  # ValueError: a directory whose config.json is missing or unknown
        if Path(model).is_dir():
            raise OSError(
                f"backbone.model={model!r} is a directory but holds no config.json that transformers can load: {err}"
            ) from err
        if model.startswith(("/", ".", "~")) or model.count("/") > 1:  # a path, not an "org/name" hub id
            raise OSError(
                f"backbone.model={model!r}: no such directory. Set backbone.model to the directory holding the "
                f"checkpoint's config.json (a `save_pretrained` or `hf download --local-dir` directory), or to a "
                f"hub id such as 'Qwen/Qwen2.5-VL-7B-Instruct'."
            ) from err
        if isinstance(err, ValueError):  # fetched, but this transformers does not know the model type
            raise
        raise OSError(
            f"backbone.model={model!r} is not a local directory and could not be downloaded from the Hugging Face "
            f"Hub ({str(err).splitlines()[0]}). To run offline, download it where there is network "
            f"(`hf download {model} --local-dir /path/to/model`), copy the directory here and set "
            f"backbone.model=/path/to/model (the directory holding config.json); or point HF_HOME at a cache that "
            f"already holds it and set HF_HUB_OFFLINE=1."
        ) from err


def _check_image_text_to_text(model: str, config, trust_remote_code: bool) -> None:
    if config.model_type in MODEL_FOR_IMAGE_TEXT_TO_TEXT_MAPPING_NAMES:
        return
    if trust_remote_code and "AutoModelForImageTextToText" in (getattr(config, "auto_map", None) or {}):
        return
    supported = ", ".join(sorted(set(MODEL_FOR_IMAGE_TEXT_TO_TEXT_MAPPING_NAMES.values())))
    architectures = ", ".join(config.architectures or []) or "no architectures listed"
    raise ValueError(
        f"backbone.model={model!r} is a {config.model_type!r} model ({architectures}), which "
        f"AutoModelForImageTextToText cannot load: the agent must take images and text and generate text. "
        f"The paper's backbones are Qwen2_5_VLForConditionalGeneration and Gemma3ForConditionalGeneration; "
        f"all supported classes: {supported}"
    )
