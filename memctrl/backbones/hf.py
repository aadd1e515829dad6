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

The embedding pools the hidden states at ``embedding_layer`` over the span ``embedding_span`` names
(embedding_span.py: ``"observation"``, the paper's ``(O_c, I)``; ``"context"``, ``(O_c, I, c)``).

The options are :class:`~memctrl.backbones.hf_options.HFOptions`'s fields, checked there. ``prompt`` picks the
prompt style (prompts.py: ``"full"``, EmbodiedBench's; compact_prompts.py: ``"compact"`` and ``"lean"``, short ones
for small models) and ``describe_observation=False`` leaves the current observation's text description out, so the agent
has only the image for what it sees now.

``prefix_cache=True`` computes the episode text's KV once per episode and reuses it at every step
(prefix_cache.py): the same tokens and embeddings, with only the rest of the prompt prefilled. ``prompt_tokens``
counts the tokens actually prefilled (each prefix once), ``prompt_tokens_presented`` every prompt token.

Decoding is greedy (EmbodiedBench runs local models at temperature 0), so batched and one-at-a-time calls give
the same responses up to floating-point ties. ``json_schema=True`` also decodes as EmbodiedBench does: every
acting response is held to its JSON schema (json_schema.py, a logits processor given to both ``generate`` calls);
the keep question's answer stays free. ``important_rules`` and ``image_first`` shape the EmbodiedBench prompts
(eb_prompts.py); with the image first the embedding ends at the end of the text after it (embedding_span.py).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from PIL import Image
from transformers import GenerationConfig, LogitsProcessorList

from memctrl.backbones import prompts
from memctrl.backbones.decoding import parse_yes_no
from memctrl.backbones.eb_prompts import EB_PROMPT_ENVS, eb_action_messages, eb_embed_messages, eb_span_text
from memctrl.backbones.embedding_span import context_ends, pool_span, span_ends
from memctrl.backbones.hf_options import HF_KEYS, HFOptions, load_frozen_model, load_model_config
from memctrl.backbones.json_schema import SchemaConstraint
from memctrl.backbones.prefix_cache import CachedBatch, PrefixCache
from memctrl.memory import MemoryEntry

KEEP_MAX_NEW_TOKENS = 8  # the μ_Simple answer is one word; a chat model may add a period or "Yes, because"


class HFBackbone:
    """A frozen Hugging Face MLLM implementing the ``Backbone`` protocol.

    Args:
        model: a hub id (``"Qwen/Qwen2.5-VL-7B-Instruct"``) or a local ``save_pretrained`` directory.

    Keyword Args:
        options: any other field of :class:`~memctrl.backbones.hf_options.HFOptions` (``dtype``, ``device``,
            ``prompt``, ``embedding_span``, ...), which lists and checks them.

    Examples:
        >>> backbone = HFBackbone("/models/Qwen2.5-VL-7B-Instruct", dtype="bfloat16", device="cuda")  # doctest: +SKIP
        >>> texts, emb = backbone.act_and_embed(observations, instructions, contexts, action_names)  # doctest: +SKIP
        >>> emb.shape == (len(observations), backbone.embedding_dim)  # doctest: +SKIP
        True
    """

    def __init__(self, model: str, **options: Any) -> None:
        opts = HFOptions(model=model, **options)
        embedding_layer, prompt = opts.embedding_layer, opts.prompt
        self.name = model
        self.pooling = opts.pooling
        self.max_new_tokens = opts.max_new_tokens
        self.context_images = opts.context_images
        self.image_size = opts.image_size
        self.prompt = prompt
        # EmbodiedBench's prompts are laid out as the full one (episode text first, then the header and image) and
        # ask the keep question in the full style.
        self._style = "full" if prompt in EB_PROMPT_ENVS else prompt
        # Prompt tokens prefilled so far (padding excluded), what memory costs in compute; and the prompt tokens in
        # the prompts, prefilled or taken from the prefix cache.
        self.prompt_tokens = 0
        self.prompt_tokens_presented = 0
        self.describe_observation = opts.describe_observation
        self.embedding_span = opts.embedding_span
        # EmbodiedBench's prompts' options (hf_options.py checks that only they are given them).
        self.eb_options = {"important_rules": opts.important_rules, "image_first": opts.image_first}

        config = load_model_config(model, opts.trust_remote_code)
        text_config = config.get_text_config()
        self.embedding_dim: int = text_config.hidden_size
        self.embeds_context = opts.embedding_span == "context"  # else the pooled prefix precedes the context
        self.embeds_action = False  # ... and the response
        num_states = text_config.num_hidden_layers + 1
        if not -num_states <= embedding_layer < num_states:
            raise ValueError(
                f"embedding_layer {embedding_layer} is out of range for {model!r}, whose hidden_states has "
                f"{num_states} entries; valid: {-num_states} .. {num_states - 1}"
            )
        self.embedding_layer = embedding_layer

        self.processor, self.model, self._eos_ids, self._pad_id = load_frozen_model(opts, config)
        self.image_token_id: int = config.image_token_id
        self.prefix_cache = (
            PrefixCache(self.model, self.processor.tokenizer, embedding_layer) if opts.prefix_cache else None
        )
        # EmbodiedBench's JSON schema compiled for this tokenizer (json_schema.py); None: free text.
        self.schema = (
            SchemaConstraint(self.processor.tokenizer, text_config.vocab_size, self._eos_ids)
            if opts.json_schema
            else None
        )

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any]) -> HFBackbone:
        """Build from a ``backbone:`` config block (a dict or an OmegaConf node).

        ``kind`` may be present and must be ``"hf"``; every other key must be a field of ``HFOptions``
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
        rows = list(zip(observations, instructions, contexts, action_names, strict=True))
        if self.prompt in EB_PROMPT_ENVS:
            chats = [eb_embed_messages(obs, instr, ctx, names, env=self.prompt, **self.eb_options)
                     for obs, instr, ctx, names in rows]  # fmt: skip
        else:
            chats = [
                prompts.embed_messages(
                    obs, instr, list(ctx) if self.embeds_context else None, action_names=names, style=self._style,
                    describe_observation=self.describe_observation,
                )
                for obs, instr, ctx, names in rows
            ]  # fmt: skip
        return self._run(chats, instructions, max_new_tokens=0, spans=self._spans(rows))[1]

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
        rows = list(zip(observations, instructions, contexts, action_names, strict=True))
        if self.prompt in EB_PROMPT_ENVS:
            # EmbodiedBench describes its JSON in the prompt only to a model served without the schema.
            chats = [eb_action_messages(obs, instr, ctx, names, env=self.prompt, context_images=self.context_images,
                                        json_template=self.schema is None, **self.eb_options)
                     for obs, instr, ctx, names in rows]  # fmt: skip
        else:
            chats = [prompts.action_messages(obs, instr, ctx, names, context_images=self.context_images,
                                             style=self.prompt, describe_observation=self.describe_observation,
                                             memory_first=self.embeds_context)
                     for obs, instr, ctx, names in rows]  # fmt: skip
        return self._run(chats, instructions, max_new_tokens=self.max_new_tokens, spans=self._spans(rows),
                         constrained=True)  # fmt: skip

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

    def _spans(self, rows: Sequence[tuple]) -> list[str] | None:
        """The text each row's embedding pools up to, where it is not the current image's end: the image-first
        EmbodiedBench prompt's episode text and description (``image_first``); else None."""
        if not self.eb_options["image_first"]:
            return None
        important_rules = self.eb_options["important_rules"]
        return [eb_span_text(obs, instr, ctx, names, env=self.prompt, important_rules=important_rules)
                for obs, instr, ctx, names in rows]  # fmt: skip

    def _run(
        self,
        chats: list[prompts.ChatPrompt],
        instructions: Sequence[str],
        max_new_tokens: int,
        *,
        pool: bool = True,
        spans: list[str] | None = None,
        constrained: bool = False,
    ) -> tuple[list[str], torch.Tensor]:
        """Responses of up to ``max_new_tokens`` tokens (0: none) and the ``(B, D)`` embeddings (``pool=False``:
        the keep question, whose span the embedding span does not describe, pools the current image). ``spans``:
        each row's embedding ends with that text (:meth:`_spans`). ``constrained``: an acting response, held to
        the JSON schema with ``json_schema``."""
        texts = self._template(chats)
        inputs = self._encode(chats, texts)
        ends = None
        if pool and (self.embeds_context or spans is not None):
            images = [[self._image(arrays[0])] for _, arrays in chats]
            if spans is None:
                ends = context_ends(self.processor, chats, texts, images, inputs["attention_mask"])
            else:
                ends = span_ends(
                    self.processor, texts, spans, images, inputs["input_ids"], inputs["attention_mask"]
                )
        # One processor for both generate calls: it reads token 1 from the second call's input_ids.
        schema = LogitsProcessorList([self.schema.processor()]) if constrained and self.schema else None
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
                logits_processor=schema,
            )
            # (B, L - C, D): the hidden states at embedding_layer of the positions not taken from the cache.
            hidden = prefill.hidden_states[0][self.embedding_layer]
            pooled = pool_span(
                hidden, inputs["input_ids"], mask, self.image_token_id, self.pooling, ends, reused
            )  # (B, D)
            sequences, cache = prefill.sequences, prefill.cache  # (B, L + 1): the prompt and token 1
            del prefill, hidden  # free the (B, L, D) hidden states before decoding
            tokens = sequences[:, prompt_len:]  # (B, 1)
            if max_new_tokens > 1 and not self._ended(tokens).all():
                rest = self.model.generate(
                    input_ids=sequences,
                    attention_mask=torch.cat([mask, mask.new_ones(mask.shape[0], 1)], dim=1),
                    cache=cache,
                    generation_config=self._generation_config(max_new_tokens - 1),
                    logits_processor=schema,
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
