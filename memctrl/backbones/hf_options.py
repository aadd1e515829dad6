"""What an ``HFBackbone`` is built with: :class:`HFOptions`, the one list of its options (the keys a ``backbone:``
block of kind ``"hf"`` may set, which configs/backbone/hf.yaml holds, tested), checked when they are made;
:func:`load_model_config`, which loads a checkpoint's config and says why one cannot be the agent; and
:func:`load_frozen_model`, which loads the processor and the frozen model those options ask for."""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path
from typing import Literal

import torch
from transformers import (
    AttentionInterface,
    AutoConfig,
    AutoModelForImageTextToText,
    AutoProcessor,
    PretrainedConfig,
    ProcessorMixin,
)
from transformers.models.auto.modeling_auto import MODEL_FOR_IMAGE_TEXT_TO_TEXT_MAPPING_NAMES

from memctrl.backbones import attention
from memctrl.backbones.compact_prompts import COMPACT_STYLES
from memctrl.backbones.eb_prompts import EB_PROMPT_ENVS
from memctrl.backbones.json_schema import import_xgrammar
from memctrl.backbones.prompts import PROMPT_STYLES

DTYPES: dict[str, torch.dtype | str] = {
    "auto": "auto",  # the checkpoint's own dtype
    "float32": torch.float32,
    "bfloat16": torch.bfloat16,
    "float16": torch.float16,
}
POOLINGS = ("last", "mean")
EMBEDDING_SPANS = ("observation", "context")
PROMPTS = (*PROMPT_STYLES, *EB_PROMPT_ENVS)


@dataclass(frozen=True, kw_only=True)
class HFOptions:
    """The options of an ``HFBackbone``, checked on construction (those that need the checkpoint's config, such as
    ``embedding_layer``'s range, when the model loads). The defaults here are the constructor's;
    configs/backbone/hf.yaml sets its own CPU values for some of them.

    Keyword Args:
        model: a hub id (``"Qwen/Qwen2.5-VL-7B-Instruct"``) or a local ``save_pretrained`` directory.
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
        prompt: ``"full"`` (EmbodiedBench's prompt shape), ``"compact"`` (a short one,
            ``compact_prompts.compact_messages``), ``"lean"`` (compact less its constant lines: for agents trained
            on it, ``memctrl.agent``) or ``"eb_alfred"`` / ``"eb_habitat"`` (EmbodiedBench's own text for that
            simulator, with its in-context examples: ``eb_prompts.eb_action_messages``).
        describe_observation: put the current observation's text description in the prompt; ``False`` leaves
            only its image.
        embedding_span: ``"observation"`` pools up to the current image (``(O_c, I)``, the paper's), ``"context"``
            up to the end of the memory (``(O_c, I, c)``); both from the one prefill.
        prefix_cache: reuse each episode's prompt prefix KV across its steps (prefix_cache.py); the same outputs.
        json_schema: constrain every acting response to EmbodiedBench's JSON schema, as EmbodiedBench decodes local
            models (json_schema.py; needs xgrammar, ``pip install 'memctrl[json]'``). The EmbodiedBench prompts
            then leave out their JSON description, as EmbodiedBench does for a model served with the schema.
            Off: free text, read by action name all the same (the paper's decoder, decoding.py).
        important_rules: the EmbodiedBench prompts show the paper's Important Rules after EmbodiedBench's
            guidelines; ``False`` shows EmbodiedBench's system prompt alone.
        image_first: the EmbodiedBench prompts put the current image before all text, as EmbodiedBench sends
            it (the embedding then pools up to the end of the episode text, eb_prompts.eb_span_text); ``False``:
            episode text, header, then the image (the paper's layout, whose episode text ``prefix_cache``
            reuses).
    """

    model: str
    dtype: str = "float32"
    device: str = "cpu"
    attn_implementation: str | None = None
    trust_remote_code: bool = False
    embedding_layer: int = -1
    pooling: Literal["last", "mean"] = "last"
    max_new_tokens: int = 256
    context_images: int = 0
    image_size: int = 224
    prompt: Literal["full", "compact", "lean", "eb_alfred", "eb_habitat"] = "full"
    describe_observation: bool = True
    embedding_span: Literal["observation", "context"] = "observation"
    prefix_cache: bool = True
    json_schema: bool = False
    important_rules: bool = True
    image_first: bool = False

    def __post_init__(self) -> None:
        if self.dtype not in DTYPES:
            raise ValueError(f"dtype {self.dtype!r} is not supported; valid: {sorted(DTYPES)}")
        if self.pooling not in POOLINGS:
            raise ValueError(f"pooling {self.pooling!r} is not supported; valid: {POOLINGS}")
        for name, least in (("max_new_tokens", 1), ("context_images", 0)):
            if getattr(self, name) < least:
                raise ValueError(f"{name} must be >= {least}, got {getattr(self, name)}")
        if self.prompt not in PROMPTS:
            raise ValueError(f"prompt {self.prompt!r} is not supported; valid: {PROMPTS}")
        if self.prompt in EB_PROMPT_ENVS and self.embedding_span != "observation":
            raise ValueError(
                f"prompt={self.prompt!r} keeps EmbodiedBench's layout: it needs embedding_span='observation'"
            )
        if self.embedding_span not in EMBEDDING_SPANS:
            raise ValueError(
                f"embedding_span {self.embedding_span!r} is not supported; valid: {EMBEDDING_SPANS}"
            )
        if self.prompt in COMPACT_STYLES and self.context_images:
            raise ValueError(
                f"context_images needs prompt='full'; the {self.prompt} prompt shows no context images"
            )
        if self.prompt not in EB_PROMPT_ENVS and (not self.important_rules or self.image_first):
            option = "image_first=true" if self.image_first else "important_rules=false"
            raise ValueError(
                f"{option} is an option of EmbodiedBench's own prompt: it needs prompt in {EB_PROMPT_ENVS}, "
                f"got prompt={self.prompt!r}"
            )
        if self.json_schema and self.prompt in COMPACT_STYLES:
            raise ValueError(
                f"json_schema=true constrains responses to EmbodiedBench's JSON, which the {self.prompt} prompt "
                f"does not ask for; valid prompts with it: {('full', *EB_PROMPT_ENVS)}"
            )
        if self.image_first and self.prefix_cache:
            raise ValueError(
                "image_first=true puts the image before the episode text, so no prompt prefix stays the same "
                "through an episode: set prefix_cache=false"
            )
        if self.json_schema:
            import_xgrammar()  # at start-up: a missing library names the extra to install
        if self.image_size < 1:
            raise ValueError(f"image_size must be a positive number of pixels, got {self.image_size}")
        # transformers' attention functions, with attention.py's sdpa_unpadded among them
        attentions = sorted(["eager", *AttentionInterface().valid_keys()])
        attn = self.attn_implementation
        if attn not in (None, *attentions) and "/" not in attn:
            raise ValueError(
                f"attn_implementation {attn!r} is not supported; valid: null (sdpa_unpadded on a CPU, "
                f"transformers' choice elsewhere), {attentions}, or a kernels hub repo id"
            )


# The keys a ``backbone:`` block may set for kind "hf" (besides ``kind``).
HF_KEYS = tuple(field.name for field in fields(HFOptions))


def load_model_config(model: str, trust_remote_code: bool) -> PretrainedConfig:
    """``model``'s config, if ``AutoModelForImageTextToText`` can load it; else an error that says what to set."""
    config = _load_config(model, trust_remote_code)
    _check_image_text_to_text(model, config, trust_remote_code)
    return config


def load_frozen_model(
    opts: HFOptions, config: PretrainedConfig
) -> tuple[ProcessorMixin, torch.nn.Module, list[int], int]:
    """The processor (padding on the left), the frozen model in eval mode on ``opts.device``, the end-of-sequence
    ids and the padding id that ``opts`` and ``config`` (from :func:`load_model_config`) ask for."""
    processor = AutoProcessor.from_pretrained(opts.model, trust_remote_code=opts.trust_remote_code)
    # Decoder-only batches pad on the left, so every row's last position is its last prompt token.
    processor.tokenizer.padding_side = "left"
    attn_implementation = opts.attn_implementation
    if attn_implementation is None and torch.device(opts.device).type == "cpu":
        attn_implementation = attention.NAME
    model = AutoModelForImageTextToText.from_pretrained(
        opts.model,
        config=config,
        dtype=DTYPES[opts.dtype],
        attn_implementation=attn_implementation,
        trust_remote_code=opts.trust_remote_code,
    ).to(opts.device)
    # Frozen: no gradients, no dropout; every forward of HFBackbone also runs under inference_mode.
    model.requires_grad_(False).eval()
    generation = model.generation_config
    eos = generation.eos_token_id if generation.eos_token_id is not None else processor.tokenizer.eos_token_id
    eos_ids = [eos] if isinstance(eos, int) else list(eos)
    pad = generation.pad_token_id if generation.pad_token_id is not None else processor.tokenizer.pad_token_id
    return processor, model, eos_ids, pad if pad is not None else eos_ids[0]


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
