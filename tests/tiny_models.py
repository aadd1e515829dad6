"""Tiny random Qwen2.5-VL, Qwen2-VL and Gemma-3 checkpoints (and a LLaVA shaped like ``memctrl.agent``'s), built from their config classes, for CPU tests.

Each checkpoint is a real ``save_pretrained`` directory (weights, config, generation config, tokenizer, image
processor, chat template) that ``AutoModelForImageTextToText`` / ``AutoProcessor.from_pretrained`` load exactly as
they load a hub checkpoint, so tests exercise the path users take with ``backbone.model=<dir>``. No network: the
tokenizer is a byte-level BPE trained in milliseconds on MemCtrl's own prompts (so prompts stay short in tokens),
with the special tokens and chat template of the real model family.

Use :func:`tiny_model_dir` (built once per process, i.e. once per test session) or :func:`build_tiny_model`.
"""

from __future__ import annotations

import atexit
import functools
import json
import shutil
import tempfile
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from tokenizers import Tokenizer, models, normalizers, pre_tokenizers, trainers
from transformers import (
    Gemma3Config,
    Gemma3ForConditionalGeneration,
    Gemma3ImageProcessor,
    Gemma3Processor,
    GemmaTokenizer,
    GenerationConfig,
    Qwen2_5_VLConfig,
    Qwen2_5_VLForConditionalGeneration,
    Qwen2_5_VLProcessor,
    Qwen2Tokenizer,
    Qwen2VLConfig,
    Qwen2VLForConditionalGeneration,
    Qwen2VLImageProcessor,
    Qwen2VLProcessor,
    Qwen2VLVideoProcessor,
)
from transformers.utils import logging as hf_logging

from memctrl.backbones import prompts
from memctrl.memory import MemoryEntry

TinyKind = Literal["qwen2_5_vl", "qwen2_vl", "gemma3", "llava"]
KINDS: tuple[TinyKind, ...] = ("qwen2_5_vl", "qwen2_vl", "gemma3")
# The trained agent's architecture (memctrl.agent.model: CLIP + Llama, a word-level tokenizer), 28 px images of
# 7 x 7 patches = 49 tokens. Not in KINDS: only the tests that name it build it.
LLAVA: TinyKind = "llava"

# Condensed from the models' hub chat templates: the same special tokens and turn layout.
QWEN_CHAT_TEMPLATE = (
    "{% for message in messages %}{% if loop.first and message['role'] != 'system' %}"
    "<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n{% endif %}"
    "<|im_start|>{{ message['role'] }}\n{% if message['content'] is string %}{{ message['content'] }}"
    "{% else %}{% for content in message['content'] %}{% if content['type'] == 'image' %}"
    "<|vision_start|><|image_pad|><|vision_end|>{% elif content['type'] == 'text' %}{{ content['text'] }}"
    "{% endif %}{% endfor %}{% endif %}<|im_end|>\n{% endfor %}"
    "{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)
GEMMA_CHAT_TEMPLATE = (
    "{{ bos_token }}{% for message in messages %}"
    "{{ '<start_of_turn>' + ('model' if message['role'] == 'assistant' else message['role']) + '\n' }}"
    "{% if message['content'] is string %}{{ message['content'] | trim }}{% else %}"
    "{% for item in message['content'] %}{% if item['type'] == 'image' %}{{ '<start_of_image>' }}"
    "{% elif item['type'] == 'text' %}{{ item['text'] | trim }}{% endif %}{% endfor %}{% endif %}"
    "{{ '<end_of_turn>\n' }}{% endfor %}{% if add_generation_prompt %}{{ '<start_of_turn>model\n' }}{% endif %}"
)
QWEN_SPECIAL = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>"]
QWEN_SPECIAL += ["<|image_pad|>", "<|video_pad|>"]
GEMMA_SPECIAL = ["<pad>", "<eos>", "<bos>", "<unk>", "<mask>", "<start_of_turn>", "<end_of_turn>"]
GEMMA_SPECIAL += ["<start_of_image>", "<end_of_image>", "<image_soft_token>"]
# Default image sides, in pixels. Qwen: 56 px = 4x4 patches of 14 -> 2x2 = 4 tokens after the 2x2 merge.
# Gemma: 28 px = 4x4 patches of 7, pooled 2x2 to mm_tokens_per_image = 4 tokens.
IMAGE_SIDES = {"qwen2_5_vl": 56, "qwen2_vl": 56, "gemma3": 28}

SAMPLE_ACTIONS = [
    "turn left",
    "turn right",
    "navigate to the red ball",
    "navigate to the blue key",
    "pick up the red ball",
    "pick up the blue key",
    "put down the object in hand",
    "open the grey door",
    "go through the grey door",
]


def sample_observation(step: int = 0, side: int = 64, seed: int = 0) -> dict:
    """A BabyAI-EB-shaped observation with a random ``head_rgb`` of ``side × side`` pixels."""
    rng = np.random.default_rng(seed)
    return {
        "head_rgb": rng.integers(0, 256, (side, side, 3), dtype=np.uint8),
        "description": f"You see a red ball 2 steps ahead and a grey door on your left (step {step}).",
        "objects": [],
        "carrying": None,
        "env_step": step,
    }


def _corpus() -> list[str]:
    """Text the tokenizer is trained on: MemCtrl's prompts and EmbodiedBench-style answers."""
    observation = sample_observation()
    context = [
        MemoryEntry(observation, "navigate to the red ball", "Last action executed successfully.", step=0),
        MemoryEntry(observation, "open the grey door", "Last action is invalid. The door is locked.", step=1),
    ]
    answer = json.dumps(
        {
            "visual_state_description": "A red ball is ahead.",
            "reasoning_and_reflection": "The ball is visible, so I navigate to it and pick it up.",
            "language_plan": "1. navigate to the red ball 2. pick up the red ball",
            "executable_plan": [
                {"action_id": 2, "action_name": "navigate to the red ball"},
                {"action_id": 4, "action_name": "pick up the red ball"},
            ],
        }
    )
    texts = [answer, "yes", "no", "Yes.", "No."]
    for messages, _ in (
        prompts.action_messages(observation, "pick up the red ball", context, SAMPLE_ACTIONS),
        prompts.keep_messages(observation, "pick up the red ball", context),
    ):
        texts += [item["text"] for item in messages[0]["content"] if item["type"] == "text"]
    return texts * 4


def _train_bpe(
    special: list[str], *, gemma: bool, vocab_size: int
) -> tuple[dict[str, int], list[tuple[str, str]]]:
    if gemma:  # SentencePiece-style: "▁" for spaces, byte fallback for anything unseen (as GemmaTokenizer)
        tokenizer = Tokenizer(models.BPE(unk_token="<unk>", byte_fallback=True))
        tokenizer.normalizer = normalizers.Replace(" ", "▁")
        tokenizer.pre_tokenizer = pre_tokenizers.Split(pattern=" ", behavior="merged_with_previous")
        trainer = trainers.BpeTrainer(
            vocab_size=vocab_size,
            special_tokens=special + [f"<0x{i:02X}>" for i in range(256)],
            show_progress=False,
            # Nothing splits the text before BPE, so on this tiny corpus it would learn whole prompt lines (a
            # token running from the instruction into an observation's description); real vocabularies do not.
            max_token_length=16,
        )
    else:  # GPT-2 style byte level (as Qwen2Tokenizer)
        tokenizer = Tokenizer(models.BPE())
        tokenizer.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
        trainer = trainers.BpeTrainer(
            vocab_size=vocab_size,
            special_tokens=special,
            initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
            show_progress=False,
        )
    tokenizer.train_from_iterator(_corpus(), trainer)
    merges = [tuple(pair) for pair in json.loads(tokenizer.to_str())["model"]["merges"]]
    return tokenizer.get_vocab(), merges


def _mrope_section(head_dim: int) -> list[int]:
    # Qwen's (temporal, height, width) split of the rotary half-dim, [16, 24, 24] at head_dim 128.
    third = (head_dim // 2) * 3 // 8
    return [head_dim // 2 - 2 * third, third, third]


def build_tiny_model(
    kind: TinyKind,
    directory: str | Path,
    *,
    hidden_size: int = 32,
    num_hidden_layers: int = 2,
    num_attention_heads: int = 2,
    vision_hidden_size: int = 32,
    vision_layers: int = 2,
    vocab_size: int = 1024,
    image_side: int | None = None,
    seed: int = 0,
) -> Path:
    """Build a random ``kind`` model with its processor and save both to ``directory``.

    Args:
        kind: ``"qwen2_5_vl"``, ``"qwen2_vl"`` or ``"gemma3"``.
        directory: where to ``save_pretrained`` (created if missing).

    Keyword Args:
        hidden_size, num_hidden_layers, num_attention_heads: the language model's size.
        vision_hidden_size, vision_layers: the vision tower's size.
        vocab_size: the BPE tokenizer's target vocabulary (the model's vocab is the tokenizer's length).
        image_side: the processor's image side in pixels (a multiple of 28); ``None`` for the tiny default
            (:data:`IMAGE_SIDES`). 448 gives the real models' 256 image tokens.
        seed: the weights' seed.

    Returns:
        ``directory`` as a Path, loadable with ``HFBackbone(model=str(directory))``.
    """
    if kind == LLAVA:
        return _build_tiny_llava(directory, hidden_size=hidden_size, num_hidden_layers=num_hidden_layers,
                                 num_attention_heads=num_attention_heads, seed=seed)  # fmt: skip
    if kind not in KINDS:
        raise ValueError(f"unknown tiny model kind {kind!r}; valid: {(*KINDS, LLAVA)}")
    directory = Path(directory)
    side = image_side or IMAGE_SIDES[kind]
    if side % 28:
        raise ValueError(
            f"image_side must be a multiple of 28 pixels (two 14-px patches per token), got {side}"
        )
    head_dim = hidden_size // num_attention_heads
    vision_heads = max(2, vision_hidden_size // 64)
    text = dict(
        hidden_size=hidden_size,
        intermediate_size=2 * hidden_size,
        num_hidden_layers=num_hidden_layers,
        num_attention_heads=num_attention_heads,
        num_key_value_heads=1,
        max_position_embeddings=8192,
    )
    if kind == "gemma3":
        patch = 7 if side == 28 else 14
        tokens_per_side = side // patch // 2  # SigLIP patches pooled 2x2 into image tokens
        vocab, merges = _train_bpe(GEMMA_SPECIAL, gemma=True, vocab_size=vocab_size)
        tokenizer = GemmaTokenizer(
            vocab=vocab,
            merges=merges,
            boi_token="<start_of_image>",
            eoi_token="<end_of_image>",
            image_token="<image_soft_token>",
            extra_special_tokens=["<start_of_turn>", "<end_of_turn>"],
        )
        ids = tokenizer.convert_tokens_to_ids
        config = Gemma3Config(
            text_config=dict(
                text,
                vocab_size=len(tokenizer),
                head_dim=head_dim,
                query_pre_attn_scalar=head_dim,
                sliding_window=64,  # tokens; shorter than the prompts, so the sliding layers really slide
                layer_types=["sliding_attention", "full_attention"] * (num_hidden_layers // 2)
                + ["sliding_attention"] * (num_hidden_layers % 2),
                pad_token_id=ids("<pad>"),
                eos_token_id=ids("<eos>"),
                bos_token_id=ids("<bos>"),
            ),
            vision_config=dict(
                model_type="siglip_vision_model",
                hidden_size=vision_hidden_size,
                intermediate_size=2 * vision_hidden_size,
                num_hidden_layers=vision_layers,
                num_attention_heads=vision_heads,
                image_size=side,
                patch_size=patch,
            ),
            mm_tokens_per_image=tokens_per_side**2,
            boi_token_index=ids("<start_of_image>"),
            eoi_token_index=ids("<end_of_image>"),
            image_token_index=ids("<image_soft_token>"),
        )
        processor = Gemma3Processor(
            image_processor=Gemma3ImageProcessor(size={"height": side, "width": side}),
            tokenizer=tokenizer,
            chat_template=GEMMA_CHAT_TEMPLATE,
            image_seq_length=tokens_per_side**2,
        )
        model_class = Gemma3ForConditionalGeneration
        eos, pad = [ids("<end_of_turn>"), ids("<eos>")], ids("<pad>")
    else:
        vocab, merges = _train_bpe(QWEN_SPECIAL, gemma=False, vocab_size=vocab_size)
        tokenizer = Qwen2Tokenizer(
            vocab=vocab,
            merges=merges,
            errors="replace",
            eos_token="<|im_end|>",
            pad_token="<|endoftext|>",
            extra_special_tokens=QWEN_SPECIAL[1:],
        )
        ids = tokenizer.convert_tokens_to_ids
        text = dict(
            text,
            vocab_size=len(tokenizer),
            rope_parameters={
                "rope_type": "default",
                "rope_theta": 10000.0,
                "mrope_section": _mrope_section(head_dim),
            },
            bos_token_id=ids("<|endoftext|>"),
            eos_token_id=ids("<|im_end|>"),
            pad_token_id=ids("<|endoftext|>"),
        )
        tokens = dict(
            image_token_id=ids("<|image_pad|>"),
            video_token_id=ids("<|video_pad|>"),
            vision_start_token_id=ids("<|vision_start|>"),
            vision_end_token_id=ids("<|vision_end|>"),
        )
        vision = dict(
            depth=vision_layers,
            num_heads=vision_heads,
            patch_size=14,
            spatial_merge_size=2,
            temporal_patch_size=2,
        )
        if kind == "qwen2_5_vl":
            vision.update(
                hidden_size=vision_hidden_size,
                intermediate_size=2 * vision_hidden_size,
                out_hidden_size=hidden_size,
                window_size=min(side, 112),  # px; Qwen2.5-VL's 112 px windows
                fullatt_block_indexes=[vision_layers - 1],
            )
            config = Qwen2_5_VLConfig(text_config=text, vision_config=vision, **tokens)
            model_class, processor_class = Qwen2_5_VLForConditionalGeneration, Qwen2_5_VLProcessor
        else:
            vision.update(embed_dim=vision_hidden_size, hidden_size=hidden_size, mlp_ratio=2)
            config = Qwen2VLConfig(text_config=text, vision_config=vision, **tokens)
            model_class, processor_class = Qwen2VLForConditionalGeneration, Qwen2VLProcessor
        pixels = side * side
        processor = processor_class(
            image_processor=Qwen2VLImageProcessor(
                size={"shortest_edge": pixels, "longest_edge": pixels}, patch_size=14, merge_size=2
            ),
            tokenizer=tokenizer,
            video_processor=Qwen2VLVideoProcessor(),
            chat_template=QWEN_CHAT_TEMPLATE,
        )
        eos, pad = [ids("<|im_end|>"), ids("<|endoftext|>")], ids("<|endoftext|>")
    torch.manual_seed(seed)
    model = model_class(config)
    model.generation_config = GenerationConfig(eos_token_id=eos, pad_token_id=pad)
    hf_logging.disable_progress_bar()
    model.save_pretrained(directory)
    processor.save_pretrained(directory)
    return directory


def _build_tiny_llava(
    directory: str | Path, *, hidden_size: int, num_hidden_layers: int, num_attention_heads: int, seed: int
) -> Path:
    """A random LLaVA built by ``memctrl.agent.model.build_agent`` (the trained agent's builder), saved."""
    from types import SimpleNamespace

    from memctrl.agent.model import build_agent
    from memctrl.agent.tokenizer import build_tokenizer

    directory = Path(directory)
    tokenizer = build_tokenizer(_corpus())
    model_cfg = SimpleNamespace(
        patch_size=4,  # px a patch: 28 px images
        vision_hidden_size=32,
        vision_layers=2,
        vision_heads=2,
        hidden_size=hidden_size,
        layers=num_hidden_layers,
        heads=num_attention_heads,
        kv_heads=1,
        intermediate_size=2 * hidden_size,
        max_positions=8192,  # tokens
    )
    model, processor = build_agent(tokenizer, model_cfg, seed=seed)
    hf_logging.disable_progress_bar()
    model.save_pretrained(directory)
    processor.save_pretrained(directory)
    return directory


@functools.cache
def tiny_model_dir(kind: TinyKind) -> Path:
    """A tiny ``kind`` checkpoint, built on first use and shared for the rest of the process (test session)."""
    root = Path(tempfile.mkdtemp(prefix=f"memctrl-tiny-{kind}-"))
    atexit.register(shutil.rmtree, root, ignore_errors=True)
    return build_tiny_model(kind, root / kind)
