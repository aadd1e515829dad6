"""The agent's architecture: a LLaVA (tiny CLIP vision tower + tiny Llama decoder) built from config classes.

``LlavaForConditionalGeneration`` is in ``AutoModelForImageTextToText``'s mapping, so the saved directory loads
like any hub checkpoint (``HFBackbone(model=dir)``, ``trust_remote_code`` off). The view is a 7 × 7 grid of
tiles; rendered at ``patch_size`` pixels a tile, each image patch is one tile and the image costs 49 tokens.
CLIP emits a CLS token besides the patches: ``vision_feature_select_strategy="default"`` drops it and
``num_additional_image_tokens=1`` tells the processor so (notes/small-agent.md: any other pairing mismatches
the image-token count).
"""

from __future__ import annotations

from typing import Any

import torch
from transformers import (
    CLIPImageProcessor,
    CLIPVisionConfig,
    GenerationConfig,
    LlamaConfig,
    LlavaConfig,
    LlavaForConditionalGeneration,
    LlavaProcessor,
    PreTrainedTokenizerFast,
)

from memctrl.agent.tokenizer import CHAT_TEMPLATE, END, IMAGE, PAD

VIEW_TILES = 7  # BabyAI's agent view is 7 × 7 cells
SUMMARY = "pretrain.json"  # what a finished pretraining run writes last into the agent directory


def build_agent(
    tokenizer: PreTrainedTokenizerFast, model_cfg: Any, *, seed: int
) -> tuple[LlavaForConditionalGeneration, LlavaProcessor]:
    """A randomly initialised agent and its processor.

    Args:
        tokenizer: from ``memctrl.agent.tokenizer.build_tokenizer``.
        model_cfg: the ``pretrain.model`` block (``patch_size``, ``vision_hidden_size``, ``vision_layers``,
            ``vision_heads``, ``hidden_size``, ``layers``, ``heads``, ``kv_heads``, ``intermediate_size``,
            ``max_positions``).

    Keyword Args:
        seed: seeds the initial weights.
    """
    side = VIEW_TILES * model_cfg.patch_size  # px
    ids = tokenizer.convert_tokens_to_ids
    vision = CLIPVisionConfig(
        hidden_size=model_cfg.vision_hidden_size,
        intermediate_size=4 * model_cfg.vision_hidden_size,
        num_hidden_layers=model_cfg.vision_layers,
        num_attention_heads=model_cfg.vision_heads,
        image_size=side,
        patch_size=model_cfg.patch_size,
    )
    text = LlamaConfig(
        vocab_size=len(tokenizer),
        hidden_size=model_cfg.hidden_size,
        intermediate_size=model_cfg.intermediate_size,
        num_hidden_layers=model_cfg.layers,
        num_attention_heads=model_cfg.heads,
        num_key_value_heads=model_cfg.kv_heads,
        max_position_embeddings=model_cfg.max_positions,
        pad_token_id=ids(PAD),
        eos_token_id=ids(END),
        bos_token_id=None,
        tie_word_embeddings=True,
    )
    config = LlavaConfig(
        vision_config=vision,
        text_config=text,
        image_token_index=ids(IMAGE),
        image_seq_length=VIEW_TILES**2,
        vision_feature_select_strategy="default",
        vision_feature_layer=-1,
        tie_word_embeddings=True,
    )
    torch.manual_seed(seed)
    model = LlavaForConditionalGeneration(config)
    model.generation_config = GenerationConfig(eos_token_id=ids(END), pad_token_id=ids(PAD))
    processor = LlavaProcessor(
        image_processor=CLIPImageProcessor(
            size={"shortest_edge": side},
            crop_size={"height": side, "width": side},
            resample=2,  # PIL bilinear
        ),
        tokenizer=tokenizer,
        patch_size=model_cfg.patch_size,
        vision_feature_select_strategy="default",
        chat_template=CHAT_TEMPLATE,
        num_additional_image_tokens=1,
        image_token=IMAGE,
    )
    return model, processor


LAYER = "model.language_model.layers."  # the decoder layers' prefix in a LLaVA's state dict


def load_deeper(model: LlavaForConditionalGeneration, trained: dict[str, torch.Tensor]) -> int:
    """Load a trained agent's weights into ``model``, whose decoder may have r times its layers; returns r.

    Trained decoder layer i becomes layer i·r, and each layer between starts as the identity: its attention output
    and MLP down projections are zero, so it adds nothing to the residual stream (the rest of it keeps ``model``'s
    random init, which trains as soon as those projections move). The grown agent therefore computes what the
    trained one did, token for token (Net2DeeperNet, Chen et al. 2016, in its residual form), and its new layers
    are capacity the warm restart can use. Everything but the decoder layers must match in shape.
    """
    have = model.config.text_config.num_hidden_layers
    trained_layers = 1 + max(int(k[len(LAYER) :].split(".")[0]) for k in trained if k.startswith(LAYER))
    if have % trained_layers:
        raise ValueError(
            f"cannot grow a {trained_layers}-layer agent to {have} layers: the layers must be a multiple of "
            f"{trained_layers} (pretrain.model.layers = {trained_layers} · r)"
        )
    ratio = have // trained_layers
    state = model.state_dict()
    for key, value in trained.items():
        if key.startswith(LAYER):
            index, rest = key[len(LAYER) :].split(".", 1)
            key = f"{LAYER}{int(index) * ratio}.{rest}"
        if key not in state or state[key].shape != value.shape:
            shape = None if key not in state else tuple(state[key].shape)
            raise ValueError(f"the trained agent's {key} {tuple(value.shape)} does not fit this agent's {shape}")
        state[key] = value
    for layer in range(have):
        if layer % ratio:
            for name in ("self_attn.o_proj.weight", "mlp.down_proj.weight"):
                state[f"{LAYER}{layer}.{name}"] = torch.zeros_like(state[f"{LAYER}{layer}.{name}"])
    model.load_state_dict(state)
    return ratio


def parameter_count(model: torch.nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
