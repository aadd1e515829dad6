"""Agent steps per second of HFBackbone, batched vs one episode at a time, and the memory head's share of a step.

A step is one ``act_and_embed`` per episode: one prefill that yields the embedding, then greedy generation from
its cache. "batched" serves B episodes with one call; "sequential" makes B calls of one episode each, on the same
observations, contexts and action lists, so both do the same work. The head is the paper's 3-layer MLP μ,
timed on a step's worth of ``(B, D)`` embeddings.

    python benchmarks/backbone_throughput.py                     # tiny random Qwen2.5-VL on the CPU
    python benchmarks/backbone_throughput.py --model D/agent --prompt compact --image-side 56 --max-new-tokens 16
                                                                 # a local checkpoint, e.g. the trained agent
    python benchmarks/backbone_throughput.py --device cuda --dtype bfloat16 --hidden-size 1536 --layers 12 \\
        --heads 12 --vision-hidden-size 512 --vision-layers 8 --image-side 448 --max-new-tokens 64  # see gpu_check.sh

Prints a table, the B = 8 step split into its prefill (the step with one new token) and its decode (the rest),
then ``head_share_b8: PCT``, then the headline ``batched_speedup_b8: VALUE`` last. ``--profile-prefill`` adds
torch.profiler's top ops of one batched prefill.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
from torch import nn

# The tiny checkpoints are built by the tests' helper; a benchmark must not need the hub either.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from tiny_models import KINDS, build_tiny_model, sample_observation  # noqa: E402

from memctrl.backbones.hf import HFBackbone  # noqa: E402
from memctrl.memory import MemoryEntry  # noqa: E402

INSTRUCTION = "pick up the red ball, then put it next to the blue box"
COLORS = ("red", "green", "blue", "purple", "yellow", "grey")
# A BabyAI-EB-sized action list: 6 colours x (ball, key, box) x (navigate, pick up) + doors + turns.
ACTION_NAMES = (
    [
        f"{verb} the {color} {kind}"
        for verb in ("navigate to", "pick up")
        for color in COLORS
        for kind in ("ball", "key", "box")
    ]
    + [f"{verb} the {color} door" for verb in ("open", "go through") for color in COLORS[:3]]
    + ["put down the object in hand", "turn left", "turn right"]
)


def episodes(batch: int, image_px: int, horizon: int) -> tuple[list, list, list, list]:
    """B synthetic episodes mid-way: a current observation and ``horizon`` kept entries each."""
    observations = [sample_observation(step=horizon, side=image_px, seed=i) for i in range(batch)]
    contexts = [
        [
            MemoryEntry(
                sample_observation(step=t, side=image_px, seed=100 * i + t),
                ACTION_NAMES[(i + t) % 20],
                "Last action executed successfully.",
                step=t,
            )
            for t in range(horizon)
        ]
        for i in range(batch)
    ]
    return observations, [INSTRUCTION] * batch, contexts, [ACTION_NAMES] * batch


def time_steps(backbone: HFBackbone, batch: int, steps: int, args) -> dict[str, float]:
    """Median seconds per step of each mode.

    The two modes alternate step by step (after one warm-up step each: allocator, kernels, processor caches), so a
    busy shared CPU slows both alike rather than whichever ran during the busy spell; the median resists the rest.
    """
    observations, instructions, contexts, names = episodes(batch, args.obs_px, args.horizon)

    def sequential() -> None:
        for o, i, c, n in zip(observations, instructions, contexts, names, strict=True):
            backbone.act_and_embed([o], [i], [c], [n])

    def batched() -> None:
        backbone.act_and_embed(observations, instructions, contexts, names)

    modes = {"sequential": sequential, "batched": batched}
    for step in modes.values():
        step()
    seconds: dict[str, list[float]] = {mode: [] for mode in modes}
    for _ in range(steps):
        for mode, step in modes.items():
            _sync(backbone)
            start = time.perf_counter()
            step()
            _sync(backbone)
            seconds[mode].append(time.perf_counter() - start)
    return {mode: statistics.median(times) for mode, times in seconds.items()}


def head_seconds(embeddings: torch.Tensor, repeats: int = 200) -> float:
    """Seconds for one forward of μ on a ``(B, D)`` batch of embeddings, as the collector runs it each step (the
    cost does not depend on the values)."""
    dim = embeddings.shape[1]
    head = nn.Sequential(nn.Linear(dim, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, 1))
    with torch.no_grad():
        head(embeddings)
        start = time.perf_counter()
        for _ in range(repeats):
            head(embeddings)
    return (time.perf_counter() - start) / repeats


def profile_prefill(backbone: HFBackbone, args) -> None:
    """torch.profiler's top ops, by self CPU time, of one batched B = 8 step with one new token (the prefill)."""
    from torch.profiler import ProfilerActivity, profile

    observations, instructions, contexts, names = episodes(8, args.obs_px, args.horizon)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        backbone.act_and_embed(observations, instructions, contexts, names)
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=6))


def _sync(backbone: HFBackbone) -> None:
    if backbone.model.device.type == "cuda":
        torch.cuda.synchronize()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kind", choices=KINDS, default="qwen2_5_vl")
    parser.add_argument(
        "--model",
        default=None,
        help="a local save_pretrained directory to time instead of a tiny random --kind",
    )
    parser.add_argument(
        "--prompt", choices=("full", "compact"), default="full", help="HFBackbone's prompt style"
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", default="float32")
    parser.add_argument("--hidden-size", type=int, default=64)
    parser.add_argument("--layers", type=int, default=2)
    parser.add_argument("--heads", type=int, default=2)
    parser.add_argument("--vision-hidden-size", type=int, default=32)
    parser.add_argument("--vision-layers", type=int, default=2)
    parser.add_argument(
        "--image-side", type=int, default=None, help="processor image side, px (multiple of 28)"
    )
    parser.add_argument(
        "--obs-px", type=int, default=224, help="head_rgb side of the synthetic observations, px"
    )
    parser.add_argument(
        "--max-new-tokens", type=int, default=256, help="an EmbodiedBench answer is 300-600 tokens"
    )
    parser.add_argument(
        "--attn-implementation",
        default=None,
        help="HFBackbone's attn_implementation; default: its own (sdpa_unpadded on a CPU), or e.g. sdpa",
    )
    parser.add_argument("--horizon", type=int, default=3, help="kept entries in each episode's context")
    parser.add_argument("--steps", type=int, default=3, help="timed steps per configuration")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 4, 8])
    # Tiny ops gain little from more threads, and on a shared CPU OpenMP's spinning barriers stall for seconds.
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument(
        "--profile-prefill", action="store_true", help="also print the top ops of one batched B = 8 prefill"
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if 8 not in args.batches:
        parser.error("--batches must include 8 (the headline figure is at B = 8)")

    with tempfile.TemporaryDirectory() as directory:
        if args.model is None:
            build_tiny_model(
                args.kind, Path(directory) / args.kind, hidden_size=args.hidden_size, num_hidden_layers=args.layers,
                num_attention_heads=args.heads, vision_hidden_size=args.vision_hidden_size,
                vision_layers=args.vision_layers, image_side=args.image_side,
            )  # fmt: skip
        image_size = args.image_side or (56 if args.kind != "gemma3" else 28)
        backbone = HFBackbone(
            args.model or str(Path(directory) / args.kind), dtype=args.dtype, device=args.device,
            max_new_tokens=args.max_new_tokens, image_size=image_size, attn_implementation=args.attn_implementation,
            prompt=args.prompt,
        )  # fmt: skip
        params = sum(p.numel() for p in backbone.model.parameters())
        device = torch.cuda.get_device_name() if backbone.model.device.type == "cuda" else "cpu"
        name = args.model or f"random {args.kind}"
        print(
            f"model: {name}, {params / 1e6:.1f} M params, {args.dtype}, on {device}; "
            f"D = {backbone.embedding_dim}, {len(ACTION_NAMES)} actions, context {args.horizon}, "
            f"max_new_tokens {args.max_new_tokens}, torch threads {torch.get_num_threads()}, "
            f"attention {backbone.model.config._attn_implementation}"
        )
        print(f"{'B':>3} {'mode':>10} {'s/step':>9} {'agent steps/s':>14}")
        rates: dict[tuple[int, str], float] = {}
        for batch in args.batches:
            seconds = time_steps(backbone, batch, args.steps, args)
            for mode in ("sequential", "batched"):
                rates[batch, mode] = batch / seconds[mode]
                print(f"{batch:>3} {mode:>10} {seconds[mode]:>9.4f} {batch / seconds[mode]:>14.2f}")
            if batch == 8:
                full = seconds  # the whole B = 8 step, split below
                head_share = head_seconds(torch.zeros(8, backbone.embedding_dim)) / seconds["batched"]
        # Where batching pays: the prefill alone (one new token) against the rest, the decode, at B = 8.
        backbone.max_new_tokens = 1
        prefill = time_steps(backbone, 8, args.steps, args)
        if args.profile_prefill:
            profile_prefill(backbone, args)
        backbone.max_new_tokens = args.max_new_tokens
        for phase, seconds in (("prefill", prefill), ("decode", {m: full[m] - prefill[m] for m in full})):
            print(
                f"  {phase:>7} at B = 8: sequential {seconds['sequential']:.4f} s, batched {seconds['batched']:.4f} s"
                f" ({seconds['sequential'] / seconds['batched']:.2f}x)"
            )
        for batch in (b for b in args.batches if b != 8):
            print(f"batched_speedup_b{batch}: {rates[batch, 'batched'] / rates[batch, 'sequential']:.2f}")
        print(f"head_share_b8: {100 * head_share:.4f}%  (3-layer MLP forward on (8, D) vs one batched step)")
        print(f"batched_speedup_b8: {rates[8, 'batched'] / rates[8, 'sequential']:.2f}")


if __name__ == "__main__":
    main()
