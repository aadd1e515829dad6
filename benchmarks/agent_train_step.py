"""How long one training step of the agent takes, with the padding mask and without it (``data.losses``).

Builds the default agent (``configs/pretrain/default.yaml``, untrained: the step's cost does not depend on the
weights) and the processor of a trained one, draws one chunk of demonstrations as pretraining does, and times
forward + backward + AdamW per batch, one torch thread, after two warm-up batches.

    python benchmarks/agent_train_step.py --processor D/agent [--batches 12] [pretrain.model.layers=4 ...]

It also times making the demonstrations (``data.draw_chunk``: the teacher playing episodes) and encoding them
(``data.encode``: prompts, chat template, images) per step, against the step itself: the most a demonstration
worker process on another core could take off a step.

Headline (last line): ``causal_kernel_speedup: VALUE``, ms per step with the mask over ms without it.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from omegaconf import OmegaConf
from transformers import AutoProcessor

from memctrl.agent import data
from memctrl.agent.model import build_agent

DEFAULT = Path(__file__).resolve().parents[1] / "configs" / "pretrain" / "default.yaml"


def step_ms(model, processor, batches, *, masked: bool, prompt_weight: float) -> float:
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
    times = []
    for batch in batches:
        start = time.perf_counter()
        if masked:  # the model's own loss, padding mask included: the answer only
            loss = model(**batch).loss
        else:
            loss, _ = data.losses(model, processor, batch, prompt_weight)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        times.append(time.perf_counter() - start)
    return 1000 * sum(times[2:]) / len(times[2:])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--processor", required=True, help="a trained agent's directory (its processor is read)")
    parser.add_argument("--batches", type=int, default=12, help="batches timed (the first two are warm-up)")
    parser.add_argument("overrides", nargs="*", help="dotlist overrides of the pretrain block, e.g. model.layers=4")
    args = parser.parse_args()
    cfg = OmegaConf.merge(OmegaConf.load(DEFAULT), OmegaConf.from_dotlist(args.overrides))
    torch.set_num_threads(1)
    processor = AutoProcessor.from_pretrained(args.processor)
    model, _ = build_agent(processor.tokenizer, cfg.model, seed=0)
    model.config._attn_implementation = "sdpa"
    envs = data.train_envs(cfg.image_size)
    start = time.perf_counter()
    chunk = data.draw_chunk(cfg, envs, 0, 0)
    draw_ms = 1000 * (time.perf_counter() - start) / len(chunk)
    start = time.perf_counter()
    batches = [data.encode(processor, rows, cfg) for rows in chunk]
    encode_ms = 1000 * (time.perf_counter() - start) / len(chunk)
    batches = batches[: args.batches]
    tokens = sum(b["input_ids"].numel() for b in batches) / len(batches)
    masked = step_ms(model, processor, batches, masked=True, prompt_weight=0.0)
    causal = step_ms(model, processor, batches, masked=False, prompt_weight=0.0)
    with_prompt = step_ms(model, processor, batches, masked=False, prompt_weight=cfg.prompt_loss_weight)
    print(f"tokens per batch: {tokens:.0f} ({cfg.batch_size} rows)")
    print(f"ms per step: padding mask {masked:.0f}, causal kernel {causal:.0f}, "
          f"causal + prompt loss {with_prompt:.0f}")  # fmt: skip
    print(f"ms per step to make the demonstrations {draw_ms:.1f} and to encode them {encode_ms:.1f} "
          f"({cfg.steps_per_chunk} steps a chunk): {(draw_ms + encode_ms) / (draw_ms + encode_ms + with_prompt):.0%} of "
          f"a step; a demonstration worker would make steps at most "
          f"{(draw_ms + encode_ms + with_prompt) / with_prompt:.2f}x as fast")  # fmt: skip
    print(f"causal_kernel_speedup: {masked / causal:.2f}")


if __name__ == "__main__":
    main()
