"""Prefix-KV reuse (``backbone.prefix_cache``): prompt tokens prefilled and seconds per step, with and without it.

The prompt is EmbodiedBench's EB-ALFRED one (``prompt="eb_alfred"``: its system prompt and 10 examples) with an
action list of EB-ALFRED's size (162 actions, ids 0 ~ 161 as in EB's examples; each episode adds a few instance
actions, so the B prefixes differ in length). B episodes run ``--steps`` steps each; their memories start empty
and grow by one kept step per step. Both backbones see the same inputs; the script checks that they give the same
responses and (to float32 tolerance) the same embeddings, and prints the prefilled / presented token counts and
the seconds per step: step 0 (each episode's prefix prefilled once), step 1 (EB's example headings change once
there is a history: a second prefix, prefilled once) and the steps after (the steady state, every prefix reused).

Then tokens per episode of ``--episode-steps`` steps for complete memory against a memory of the last ``--horizon``
steps (a head at h = 8), counted by tokenizing each step's prompt: presented, and prefilled with reuse.

    python benchmarks/prefix_reuse.py                           # tiny random Qwen2.5-VL (hidden 64, 2 layers)
    python benchmarks/prefix_reuse.py --agent shipped           # also the shipped BabyAI-EB agent

Last line: ``prefix_reuse_speedup_b8: VALUE`` (steady-state seconds per step without reuse / with it, B = 8).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from tiny_models import build_tiny_model, sample_observation  # noqa: E402

from memctrl.agent.shipped import backbone_options, shipped_agent  # noqa: E402
from memctrl.backbones.eb_prompts import eb_action_messages  # noqa: E402
from memctrl.backbones.hf import HFBackbone  # noqa: E402
from memctrl.backbones.prefix_cache import lead_texts, prefix_lengths  # noqa: E402
from memctrl.backbones.prompts import episode_lead  # noqa: E402
from memctrl.envs.babyai.env import BabyAIEBEnv  # noqa: E402
from memctrl.memory import MemoryEntry  # noqa: E402

OBJECTS = (
    "Apple AlarmClock Bowl Bread ButterKnife Cabinet CellPhone Cloth CoffeeMachine CounterTop CreditCard Cup "
    "DeskLamp Drawer Egg Faucet FloorLamp Fork Fridge GarbageCan Kettle Knife Lettuce Microwave Mug Pan Pen "
    "Pencil Pillow Plate Pot Potato SaltShaker Sink SoapBar SoapBottle Spatula Spoon Statue Stove StoveBurner "
    "Television TissueBox Toilet Tomato Vase Watch"
).split()
ALFRED_ACTIONS = 162  # EB-ALFRED's action list: ids 0 ~ 161 in its in-context examples
INSTRUCTIONS = (
    "Put a washed apple in the fridge", "Heat a mug of coffee and put it on the table", "Put two pens in a drawer",
    "Slice the bread and put a slice on a plate", "Turn on the lamp and look at the alarm clock",
    "Put a chilled tomato on the counter", "Place a clean knife in the sink", "Put the watch in a bowl",
)  # fmt: skip


def alfred_actions(episode: int) -> list[str]:
    """162 EB-ALFRED-shaped actions (finds, pick ups, opens/closes, toggles, slices, put down), plus
    ``episode`` instance actions (``find a Cabinet_2``, ...) so that episodes' action lists differ."""
    names = [f"find a {o}" for o in OBJECTS] + [f"pick up the {o}" for o in OBJECTS]
    names += [f"open the {o}" for o in OBJECTS[:20]] + [f"close the {o}" for o in OBJECTS[:20]]
    names += [f"turn on the {o}" for o in OBJECTS[:8]] + [f"turn off the {o}" for o in OBJECTS[:8]]
    names += [f"slice the {o}" for o in OBJECTS[:11]] + ["put down the object in hand"]
    assert len(names) == ALFRED_ACTIONS, len(names)
    return names + [f"find a Cabinet_{i + 2}" for i in range(episode)]


def memory(names: list[str], kept: range, image_px: int, offset: int = 0) -> list[MemoryEntry]:
    return [MemoryEntry(sample_observation(step=t, side=image_px, seed=t), names[(7 * t + offset) % len(names)],
                        "Last action executed successfully.", step=t) for t in kept]  # fmt: skip


def alfred_steps(batch: int, steps: int, image_px: int) -> list[tuple[list, list, list, list]]:
    """Each step's inputs for B episodes; the memory holds every earlier step."""
    names = [alfred_actions(i) for i in range(batch)]
    instructions = [INSTRUCTIONS[i % len(INSTRUCTIONS)] for i in range(batch)]
    return [
        (
            [
                {**sample_observation(step=step, side=image_px, seed=100 * i + step), "eval_set": "base"}
                for i in range(batch)
            ],
            instructions,
            [memory(names[i], range(step), image_px, offset=i) for i in range(batch)],
            names,
        )  # fmt: skip
        for step in range(steps)
    ]


def agent_steps(batch: int, steps: int) -> list[tuple[list, list, list, list]]:
    """B BabyAI-EB val episodes (long_horizon) driven by a fixed action, every step kept."""
    envs = [BabyAIEBEnv("long_horizon", split="val", resolution=56) for _ in range(batch)]
    observations = [env.reset(i) for i, env in enumerate(envs)]
    contexts: list[list[MemoryEntry]] = [[] for _ in envs]
    out = []
    for _ in range(steps):
        names = [list(env.language_skill_set) for env in envs]
        instructions = [env.episode_language_instruction for env in envs]
        out.append((list(observations), instructions, [list(c) for c in contexts], names))
        for i, env in enumerate(envs):
            after, _, _, info = env.step("turn left")
            step = int(observations[i].get("env_step", 0))
            contexts[i].append(MemoryEntry(observations[i], "turn left", info["env_feedback"], step=step))
            observations[i] = after
    return out


def compare(label: str, plain: HFBackbone, reusing: HFBackbone, inputs: list) -> float:
    """Both backbones on the same steps, alternating which goes first (so a busy spell on the shared cores slows
    both); checks equal outputs; prints counts and timings; returns the steady-state speedup."""
    seconds: dict[str, list[float]] = {"plain": [], "reusing": []}
    prefilled: dict[str, list[int]] = {"plain": [], "reusing": []}
    outputs: dict[str, list] = {"plain": [], "reusing": []}
    for step, args in enumerate(inputs):
        order = [("plain", plain), ("reusing", reusing)]
        for name, backbone in order if step % 2 == 0 else order[::-1]:
            before, start = backbone.prompt_tokens, time.perf_counter()
            outputs[name].append(backbone.act_and_embed(*args))
            seconds[name].append(time.perf_counter() - start)
            prefilled[name].append(backbone.prompt_tokens - before)
    same_texts = [o[0] for o in outputs["plain"]] == [o[0] for o in outputs["reusing"]]
    diff = max(
        float((a[1] - b[1]).abs().max()) for a, b in zip(outputs["plain"], outputs["reusing"], strict=True)
    )
    steps = len(inputs)
    presented = reusing.prompt_tokens_presented
    print(f"\n{label}: {steps} steps")
    print(f"  same responses: {same_texts}; embeddings max |diff| {diff:.2e}")
    print(f"  prompt tokens presented: {presented} ({presented // steps} a step)")
    print(f"  prompt tokens prefilled: without reuse {plain.prompt_tokens} ({plain.prompt_tokens // steps} a step), "
          f"with reuse {reusing.prompt_tokens} ({reusing.prompt_tokens // steps} a step, prefixes included; "
          f"{reusing.prefix_cache.misses} prefix prefills, {reusing.prefix_cache.hits} reuses)")  # fmt: skip
    plain_s, reuse_s = seconds["plain"], seconds["reusing"]
    later = slice(2, None) if steps > 2 else slice(1, None)
    plain_later = sum(plain_s[later]) / len(plain_s[later])
    reuse_later = sum(reuse_s[later]) / len(reuse_s[later])
    for step in range(min(2, steps)):
        print(
            f"  step {step}: prompt tokens prefilled without {prefilled['plain'][step]}, with "
            f"{prefilled['reusing'][step]}; s/step without {plain_s[step]:.3f}, with {reuse_s[step]:.3f}"
        )
    steady = [sum(prefilled[name][later]) // len(prefilled[name][later]) for name in ("plain", "reusing")]
    print(
        f"  steps {later.start}..{steps - 1}: prompt tokens prefilled a step without {steady[0]}, with {steady[1]}"
    )
    print(f"  s/step, steps {later.start}..{steps - 1}: without {plain_later:.3f}, with {reuse_later:.3f} "
          f"(speedup {plain_later / reuse_later:.2f}x)")  # fmt: skip
    print(f"  s/step, all {steps} steps: without {sum(plain_s) / steps:.3f}, with {sum(reuse_s) / steps:.3f} "
          f"(speedup {sum(plain_s) / sum(reuse_s):.2f}x)")  # fmt: skip
    if not same_texts or diff > 1e-3:
        raise SystemExit(f"{label}: reuse changed the outputs")
    return plain_later / reuse_later


def tokens_per_episode(
    backbone: HFBackbone, steps: int, horizon: int | None, image_px: int
) -> tuple[int, int]:
    """(presented, prefilled with reuse) prompt tokens over one episode of ``steps`` steps; the memory keeps
    every step (``horizon=None``) or the last ``horizon``."""
    names, presented, prefilled, seen = alfred_actions(0), 0, 0, set()
    for step in range(steps):
        kept = range(step) if horizon is None else range(max(0, step - horizon), step)
        observation = {**sample_observation(step=step, side=image_px, seed=step), "eval_set": "base"}
        chat = eb_action_messages(
            observation, INSTRUCTIONS[0], memory(names, kept, image_px), names, env="eb_alfred"
        )
        text = backbone._template([chat])
        inputs = backbone._encode([chat], text)
        (cut,) = lead_texts(text, [episode_lead(chat[0], INSTRUCTIONS[0], "full")])
        (m,) = prefix_lengths(
            backbone.processor.tokenizer, [cut], inputs["input_ids"], inputs["attention_mask"]
        )
        n = int(inputs["attention_mask"].sum())
        key = tuple(inputs["input_ids"][0, :m].tolist())
        presented += n
        prefilled += n - m + (0 if key in seen else m)
        seen.add(key)
    return presented, prefilled


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--steps", type=int, default=4, help="steps per episode timed")
    parser.add_argument("--hidden-size", type=int, default=64)
    parser.add_argument("--layers", type=int, default=2)
    parser.add_argument("--heads", type=int, default=2)
    parser.add_argument("--image-side", type=int, default=56, help="px")
    parser.add_argument("--max-new-tokens", type=int, default=8)
    parser.add_argument("--episode-steps", type=int, nargs="+", default=[10, 20, 30])
    parser.add_argument("--horizon", type=int, default=8)
    parser.add_argument(
        "--agent", default=None,
        help="a trained agent directory, or 'shipped' (memctrl/agent/shipped); played with the options its "
             "pretrain.json records",
    )
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    with tempfile.TemporaryDirectory() as tmp:
        model = build_tiny_model("qwen2_5_vl", Path(tmp) / "qwen", hidden_size=args.hidden_size,
                                 num_hidden_layers=args.layers, num_attention_heads=args.heads,
                                 image_side=args.image_side)  # fmt: skip
        plain, reusing = (
            HFBackbone(
                str(model),
                prompt="eb_alfred",
                image_size=args.image_side,
                max_new_tokens=args.max_new_tokens,
                prefix_cache=on,
            )
            for on in (False, True)
        )
        print(f"tiny random Qwen2.5-VL: hidden {args.hidden_size}, {args.layers} layers, {args.heads} heads, "
              f"{args.image_side} px images; prompt eb_alfred, {ALFRED_ACTIONS}+ actions; B = {args.batch}; "
              f"{torch.get_num_threads()} thread(s)")  # fmt: skip
        steps = alfred_steps(args.batch, args.steps, args.image_side)
        speedup = compare(f"EB-ALFRED prompt, B = {args.batch}", plain, reusing, steps)

        print(f"\ntokens per episode (EB-ALFRED prompt, this tokenizer): no memory, the last {args.horizon} steps "
              f"(a head at h = {args.horizon} that keeps every step), every step (complete)")  # fmt: skip
        print(
            "  steps | memory | presented | prefilled with reuse | memory's share of presented (over no memory)"
        )
        for episode in args.episode_steps:
            none = tokens_per_episode(reusing, episode, 0, args.image_side)
            for label, horizon in (("none", 0), (f"h={args.horizon}", args.horizon), ("complete", None)):
                counts = (
                    none if horizon == 0 else tokens_per_episode(reusing, episode, horizon, args.image_side)
                )
                print(
                    f"  {episode:5d} | {label:8s} | {counts[0]:9d} | {counts[1]:9d} | +{counts[0] - none[0]}"
                )

    if args.agent:
        agent = shipped_agent() if args.agent == "shipped" else Path(args.agent)
        options = backbone_options(agent)
        plain, reusing = (HFBackbone(str(agent), prefix_cache=on, **options) for on in (False, True))
        label = f"trained agent {agent} ({options['prompt']} prompt), B = {args.batch}"
        compare(label, plain, reusing, agent_steps(args.batch, args.steps))

    print(f"prefix_reuse_speedup_b{args.batch}: {speedup:.2f}")


if __name__ == "__main__":
    main()
