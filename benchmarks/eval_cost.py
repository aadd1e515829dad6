"""What an evaluation costs: seconds and prompt tokens per episode, EmbodiedBench's way against MemCtrl's.

One model (a tiny random Qwen2.5-VL, ``prompt="eb_alfred"``: EmbodiedBench's EB-ALFRED system prompt and 10 examples,
as in ``benchmarks/prefix_reuse.py``) plays the same N synthetic episodes of EB-ALFRED's length (30 steps; 162 + i
actions in episode i, so the episodes' prefixes differ) five ways:

* (a) EmbodiedBench's: one episode at a time, the complete history (every step kept, no horizon), every prompt
  prefilled whole (``prefix_cache=False``);
* (b) MemCtrl's: B = 8 episodes in one ``act_and_embed``, a fixed-rate gate standing in for μ (it keeps step 0
  and then every ``--keep-every``-th step: 15 of 30 steps at the default 2) with a memory of the last h = 8 kept
  steps, and prefix reuse (``prefix_cache=True``);
* (c) each lever alone: batching only (B = 8), the memory only (the gate at h = 8), prefix reuse only.

Each step the agent answers, the first action its plan names is executed (a random model names none, so a scripted
EB-ALFRED action stands in, the same in every variant), and the step joins the memory if the gate keeps it
(``update_memory``). Batching and prefix reuse change no output, so (a), batching only and prefix reuse only must
give the same answers at every step, as must the memory only and (b); the script checks both and stops if not.

The variants play in lockstep: every one plays step t of all N episodes before any plays step t + 1, in an order
that rotates each step, so a busy spell on a shared machine slows them all. The seconds are the agent's calls
(the synthetic env costs nothing); one warm-up call comes first. A random model's greedy answer never ends, so
every variant is capped at the same ``--max-new-tokens`` (EmbodiedBench's answers run to 300-600 tokens).

    python benchmarks/eval_cost.py              # tiny random Qwen2.5-VL on the CPU (12 min on 2 shared cores)
    python benchmarks/eval_cost.py --steps 10   # a shorter look (about a third of the time)
    python benchmarks/eval_cost.py --steps 10 --profile   # + where (b)'s steady steps spend their time (the
                                                          # profiler slows (b): its speedup is not the benchmark's)
    python benchmarks/eval_cost.py --device cuda --hidden-size 1536 --layers 12 --heads 12 \\
        --vision-hidden-size 512 --vision-layers 8 --image-side 448 --max-new-tokens 16   # see gpu_check.sh

Prints one row per variant (tokens prefilled and presented, seconds per episode, speedup over (a)), the product
of the three levers' speedups beside the whole one, the two checks, and last ``eval_speedup_vs_eb: VALUE``
(seconds per episode of (a) / of (b)).
"""

from __future__ import annotations

import argparse
import cProfile
import math
import pstats
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from prefix_reuse import ALFRED_ACTIONS, INSTRUCTIONS, alfred_actions  # noqa: E402
from tiny_models import build_tiny_model, sample_observation  # noqa: E402

from memctrl.backbones.decoding import decode_plan  # noqa: E402
from memctrl.backbones.hf import HFBackbone  # noqa: E402
from memctrl.memory import MemoryBank, MemoryEntry, update_memory  # noqa: E402

FEEDBACK = "Last action executed successfully."


@dataclass(frozen=True)
class Variant:
    """One way of playing the episodes: the three levers, each on or off."""

    name: str
    batched: bool  # B episodes per act_and_embed, else one
    gated: bool  # the fixed-rate gate at horizon h, else the complete history
    prefix_cache: bool


VARIANTS = (
    Variant("(a) EmbodiedBench", batched=False, gated=False, prefix_cache=False),
    Variant("(c) batching only", batched=True, gated=False, prefix_cache=False),
    Variant("(c) memory only", batched=False, gated=True, prefix_cache=False),
    Variant("(c) prefix reuse only", batched=False, gated=False, prefix_cache=True),
    Variant("(b) MemCtrl", batched=True, gated=True, prefix_cache=True),
)
EB, MEMCTRL = VARIANTS[0], VARIANTS[-1]
LEVERS = VARIANTS[1:-1]


@dataclass
class Run:
    """A variant's backbone, its N memories, and what it has cost and answered so far."""

    variant: Variant
    backbone: HFBackbone
    banks: list[MemoryBank]
    seconds: float = 0.0
    answers: list[list[str]] = field(default_factory=list)  # (steps, N)


def observation(episode: int, step: int, image_px: int) -> dict:
    return {**sample_observation(step=step, side=image_px, seed=100 * episode + step), "eval_set": "base"}


@dataclass
class Episodes:
    """The N episodes every variant plays: per step, the episodes still running, what each is shown, and the
    executed action (a function of the agent's answer and the episode, the same for every variant)."""

    length: int  # steps of the longest episode
    active: Callable[[int], list[int]]  # step -> the episodes still running
    observation: Callable[[int, int], dict]  # (episode, step) -> the observation
    instruction: Callable[[int], str]
    names: Callable[[int], list[str]]
    executed: Callable[[int, int, str], MemoryEntry]  # (episode, step, answer) -> the memory entry of the step


def eb_alfred_episodes(n: int, steps: int, image_px: int) -> Episodes:
    """Synthetic EB-ALFRED episodes: ``steps`` steps each, 162 + i actions in episode i; the executed action is
    the one the plan names first, else a scripted one (a random model names none)."""
    names = [alfred_actions(i) for i in range(n)]

    def executed(i: int, step: int, answer: str) -> MemoryEntry:
        plan = decode_plan(answer, names[i])
        action = plan[0] if plan else names[i][(7 * step + i) % ALFRED_ACTIONS]  # the scripted stand-in
        return MemoryEntry(observation(i, step, image_px), action, FEEDBACK, step=step)

    return Episodes(steps, lambda step: list(range(n)), lambda i, step: observation(i, step, image_px),
                    lambda i: INSTRUCTIONS[i % len(INSTRUCTIONS)], lambda i: names[i], executed)  # fmt: skip


def teacher_episodes(n: int, steps: int, resolution: int) -> Episodes:
    """BabyAI-EB val episodes (episode i: subset ``i % 5``, index ``i // 5``) as the shipped agent's teacher plays
    them with complete memory, cut at ``steps`` steps: every variant is shown the teacher's observations and the
    teacher's action is executed, so all variants play the same steps whatever the agent answers."""
    import numpy as np

    from memctrl.agent.teacher import demonstrations
    from memctrl.envs.babyai import SUBSETS, BabyAIEBEnv

    envs = {subset: BabyAIEBEnv(subset, split="val", resolution=resolution) for subset in SUBSETS}
    rng = np.random.default_rng(0)
    played = []
    for i in range(n):
        demos = demonstrations(envs[SUBSETS[i % len(SUBSETS)]], i // len(SUBSETS), policy="complete", rate=1.0,
                               horizon=None, action_noise=0.0, rng=rng)[:steps]  # fmt: skip
        played.append(demos)
    # Step t's memory entry is the context entry the teacher's step t + 1 was shown (the last step needs none).
    entries = [[d.context[-1] for d in demos[1:]] + [None] for demos in played]
    return Episodes(max(len(d) for d in played), lambda step: [i for i in range(n) if step < len(played[i])],
                    lambda i, step: played[i][step].observation, lambda i: played[i][0].instruction,
                    lambda i: played[i][0].action_names, lambda i, step, answer: entries[i][step])  # fmt: skip


def play_step(run: Run, step: int, episodes: Episodes, batch: int, keep: bool) -> None:
    """Step ``step`` of every running episode: the agent's answers (timed), the executed actions, the memory
    updates."""
    active = episodes.active(step)
    size = batch if run.variant.batched else 1
    answers = []
    start = time.perf_counter()
    for first in range(0, len(active), size):
        rows = active[first : first + size]
        # act_and_embed returns its embeddings on the CPU, which waits for a GPU to finish.
        texts, _ = run.backbone.act_and_embed(
            [episodes.observation(i, step) for i in rows],
            [episodes.instruction(i) for i in rows],
            [run.banks[i].context() for i in rows],
            [episodes.names(i) for i in rows],
        )
        answers += texts
    run.seconds += time.perf_counter() - start
    run.answers.append(answers)
    for i, answer in zip(active, answers, strict=True):
        entry = episodes.executed(i, step, answer)
        if entry is not None:
            update_memory(run.banks[i], entry, keep or not run.variant.gated)


def check_same_answers(runs: list[Run], label: str) -> bool:
    """Whether every run gave the first run's answer at every step of every episode; prints the check line."""
    reference = runs[0].answers
    mismatches = [(r.variant.name, t, i) for r in runs[1:] for t, step in enumerate(r.answers)
                  for i, answer in enumerate(step) if answer != reference[t][i]]  # fmt: skip
    names = " = ".join(r.variant.name for r in runs)
    count = sum(len(step) for step in reference)
    print(f"same answers, {label}: {names}: {not mismatches} ({count} answers each)")
    if mismatches:
        name, t, i = mismatches[0]
        other = next(r for r in runs if r.variant.name == name).answers[t][i]
        print(f"  first difference: {name}, episode {i}, step {t}: {other!r}, not {reference[t][i]!r}")
    return not mismatches


def print_profile(profile: cProfile.Profile, top: int = 8) -> None:
    """The functions that took the most of the profiled time (their own time, callees excluded), with shares."""
    stats = pstats.Stats(profile)
    total = sum(row[2] for row in stats.stats.values())  # tottime summed is the profiled wall of one thread
    rows = sorted(stats.stats.items(), key=lambda item: item[1][2], reverse=True)[:top]
    print(f"\nprofile of (b)'s steps from step 2 on ({total:.2f} s of calls), own time per function:")
    for (path, line, name), (_, calls, own, _, _) in rows:
        print(f"  {100 * own / total:5.1f}%  {own:8.3f} s  {calls:7d} calls  {name} ({Path(path).name}:{line})")


def attention_kernel_rates(heads: int, head_dim: int, keys: int, queries: int, repeats: int = 3) -> None:
    """SDPA on the CPU: ``queries`` new tokens against ``keys`` cached ones, against one causal prefill of
    ``keys + queries`` tokens; prints both times and the ratio of query-key pairs to the ratio of times."""
    import torch.nn.functional as F

    def best(q_len: int, k_len: int, causal: bool) -> float:
        q, k = torch.randn(1, heads, q_len, head_dim), torch.randn(1, heads, k_len, head_dim)
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            F.scaled_dot_product_attention(q, k, k, is_causal=causal)
            times.append(time.perf_counter() - start)
        return min(times)

    short, long = best(queries, keys + queries, False), best(keys + queries, keys + queries, True)
    pairs = (keys + queries) / (2 * queries)  # causal L^2 / 2 pairs against queries x L
    print(f"attention kernel: {queries} queries x {keys + queries} keys {1000 * short:.2f} ms, causal prefill of "
          f"{keys + queries} tokens {1000 * long:.2f} ms: {long / short:.1f}x the time for {pairs:.1f}x the "
          f"query-key pairs (short query blocks at {long / short / pairs:.0%} of the long-sequence rate)")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--agent", choices=("tiny-qwen", "shipped"), default="tiny-qwen",
        help="tiny-qwen: a tiny random Qwen2.5-VL with EB-ALFRED's prompt on synthetic episodes; shipped: the "
             "shipped BabyAI-EB agent with its own prompt on BabyAI-EB val episodes as its teacher plays them",
    )  # fmt: skip
    parser.add_argument("--episodes", type=int, default=8, help="N, a multiple of --batch")
    parser.add_argument("--steps", type=int, default=30, help="steps per episode (EB-ALFRED's limit is 30)")
    parser.add_argument("--batch", type=int, default=8, help="B, episodes per call when batched")
    parser.add_argument(
        "--horizon", type=int, default=8, help="h, the most kept steps the gated memory shows"
    )
    parser.add_argument("--keep-every", type=int, default=2, help="the gate keeps steps 0, k, 2k, ...")
    parser.add_argument(
        "--max-new-tokens", type=int, default=8, help="the cap on every answer, every variant"
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", default="float32")
    parser.add_argument("--hidden-size", type=int, default=64)
    parser.add_argument("--layers", type=int, default=2)
    parser.add_argument("--heads", type=int, default=2)
    parser.add_argument("--vision-hidden-size", type=int, default=32)
    parser.add_argument("--vision-layers", type=int, default=2)
    parser.add_argument("--image-side", type=int, default=56, help="px (a multiple of 28)")
    # Tiny ops gain little from more threads, and on a shared CPU OpenMP's spinning barriers stall for seconds.
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--profile", action="store_true",
                        help="also cProfile (b)'s steps from step 2 on and time the attention kernel's two shapes "
                             "(the profiler slows (b): take the speedups from a run without it)")  # fmt: skip
    args = parser.parse_args()
    if args.episodes % args.batch:
        parser.error(f"--episodes ({args.episodes}) must be a multiple of --batch ({args.batch})")
    torch.set_num_threads(args.threads)

    with tempfile.TemporaryDirectory() as tmp:
        if args.agent == "shipped":
            from memctrl.agent.shipped import backbone_options, shipped_agent

            agent, options = shipped_agent(), backbone_options(shipped_agent())
            options = {**options, "device": args.device, "dtype": args.dtype}
            episodes = teacher_episodes(args.episodes, args.steps, options["image_size"])
            described = (f"the shipped BabyAI-EB agent ({agent}), prompt {options['prompt']!r}, "
                         f"{options['max_new_tokens']} new tokens at most, BabyAI-EB val episodes as its teacher "
                         f"plays them")  # fmt: skip
        else:
            agent = build_tiny_model(
                "qwen2_5_vl", Path(tmp) / "qwen", hidden_size=args.hidden_size, num_hidden_layers=args.layers,
                num_attention_heads=args.heads, vision_hidden_size=args.vision_hidden_size,
                vision_layers=args.vision_layers, image_side=args.image_side,
            )  # fmt: skip
            options = {"prompt": "eb_alfred", "dtype": args.dtype, "device": args.device,
                       "image_size": args.image_side, "max_new_tokens": args.max_new_tokens}  # fmt: skip
            episodes = eb_alfred_episodes(args.episodes, args.steps, args.image_side)
            described = (f"tiny random Qwen2.5-VL: hidden {args.hidden_size}, {args.layers} layers, {args.heads} "
                         f"heads, {args.image_side} px images; prompt eb_alfred, {ALFRED_ACTIONS}+ actions; "
                         f"answers capped at {args.max_new_tokens} new tokens")  # fmt: skip

        def backbone(prefix_cache: bool) -> HFBackbone:
            return HFBackbone(str(agent), **{**options, "prefix_cache": prefix_cache})

        runs = [
            Run(v, backbone(v.prefix_cache), [MemoryBank(args.horizon if v.gated else None)
                                              for _ in range(args.episodes)])
            for v in VARIANTS
        ]  # fmt: skip
        warm_up = backbone(prefix_cache=False)  # allocator, kernels, processor caches: paid before any timing
        warm_up.act_and_embed([episodes.observation(0, 0)], [episodes.instruction(0)], [[]], [episodes.names(0)])
        kept = math.ceil(args.steps / args.keep_every)
        device = torch.cuda.get_device_name() if runs[0].backbone.model.device.type == "cuda" else "cpu"
        steps = sum(len(episodes.active(t)) for t in range(episodes.length))
        print(f"{described}; {args.dtype} on {device}, {torch.get_num_threads()} thread(s); {args.episodes} "
              f"episodes, {steps} steps in all (at most {args.steps} each); B = {args.batch}; gate keeps steps 0, "
              f"{args.keep_every}, {2 * args.keep_every}, ... (at most {kept} of {args.steps}) at h = "
              f"{args.horizon}")  # fmt: skip

        profile = cProfile.Profile() if args.profile else None
        for step in range(episodes.length):
            keep = step % args.keep_every == 0
            turn = step % len(runs)
            for run in runs[turn:] + runs[:turn]:
                profiled = profile is not None and run.variant == MEMCTRL and step >= 2
                if profiled:
                    profile.enable()
                play_step(run, step, episodes, args.batch, keep)
                if profiled:
                    profile.disable()

    n = args.episodes
    seconds = {r.variant: r.seconds / n for r in runs}
    prefilled = {r.variant: r.backbone.prompt_tokens / n for r in runs}
    presented = {r.variant: r.backbone.prompt_tokens_presented / n for r in runs}
    print("\nper episode (means over the N episodes):")
    print(f"  {'variant':22s} | {'B':>2s} | {'memory':>13s} | {'prefix':>6s} | {'tokens prefilled':>16s} | "
          f"{'presented':>9s} | {'s / episode':>11s} | tokens vs (a) | speedup vs (a)")  # fmt: skip
    for r in runs:
        v = r.variant
        memory = f"gate, h = {args.horizon}" if v.gated else "complete"
        print(f"  {v.name:22s} | {args.batch if v.batched else 1:2d} | {memory:>13s} | "
              f"{'reuse' if v.prefix_cache else 'off':>6s} | {prefilled[v]:16,.0f} | {presented[v]:9,.0f} | "
              f"{seconds[v]:11.2f} | {prefilled[EB] / prefilled[v]:12.2f}x | {seconds[EB] / seconds[v]:13.2f}x")  # fmt: skip
    whole = seconds[EB] / seconds[MEMCTRL]
    product = math.prod(seconds[EB] / seconds[v] for v in LEVERS)
    tokens_product = math.prod(prefilled[EB] / prefilled[v] for v in LEVERS)
    print(
        f"product of the three levers' speedups: {product:.2f}x (all three together: {whole:.2f}x); "
        f"of their token ratios: {tokens_product:.2f}x (together: {prefilled[EB] / prefilled[MEMCTRL]:.2f}x)"
    )

    same = check_same_answers([r for r in runs if not r.variant.gated], "complete history")
    same &= check_same_answers([r for r in runs if r.variant.gated], f"gate at h = {args.horizon}")
    if not same:
        raise SystemExit("batching or prefix reuse changed the agent's answers")
    if profile is not None:
        print_profile(profile)
        config = runs[0].backbone.model.config
        text = getattr(config, "text_config", config)
        lead = round(prefilled[EB] / max(1, steps / n))  # tokens a prompt of (a) prefills, on average
        attention_kernel_rates(text.num_attention_heads, text.hidden_size // text.num_attention_heads,
                               keys=lead, queries=max(1, lead // 27))  # fmt: skip
    print(f"eval_speedup_vs_eb: {whole:.2f}")


if __name__ == "__main__":
    main()
