"""The agent's competence: success rates of any backbone on BabyAI-EB under a constant gate, in a plain loop.

Each subset's episodes play as one batch of ``MemoryControlEnv`` (the pipeline's own env: decode by action name,
the memory rule, ``update_memory``) with the gate fixed at keep-everything (``complete``) or keep-nothing
(``none``), so the agent is exactly what the memory heads are trained against.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from memctrl.agent.model import SUMMARY
from memctrl.envs.babyai import SUBSETS, BabyAIEBEnv
from memctrl.envs.memory_env import MemoryControlEnv

GATES = {"complete": 1.0, "none": 0.0}


def success_rates(backbone: Any, **play: Any) -> dict[str, float]:
    """Success rate per subset (and their ``"mean"``): :func:`episode_outcomes` with the same arguments, averaged."""
    return rates_of(episode_outcomes(backbone, **play))


def rates_of(outcomes: dict[str, list[int]]) -> dict[str, float]:
    """Per subset the share of its episodes solved, and ``"mean"``, the mean over the subsets."""
    rates = {subset: sum(won) / len(won) for subset, won in outcomes.items()}
    rates["mean"] = sum(rates.values()) / len(outcomes)
    return rates


def episode_outcomes(
    backbone: Any,
    *,
    split: str,
    episodes: int,
    gate: str = "complete",
    horizon: int | None = 8,
    subsets: Sequence[str] = SUBSETS,
    resolution: int = 56,
    seed: int = 0,
) -> dict[str, list[int]]:
    """Per subset, each of episodes ``0 .. episodes - 1`` of ``split``: 1 if the agent solved it, else 0. Two
    agents played on the same arguments meet the same episodes, so their outcomes compare episode by episode.

    Args:
        backbone: the frozen agent (``HFBackbone`` or any ``Backbone``).

    Keyword Args:
        split: BabyAI-EB split (``"val"`` to choose settings, ``"eval"`` once at the end).
        episodes: episodes per subset, played as one batch.
        gate: ``"complete"`` or ``"none"``.
        horizon: the most entries handed to the agent (``None``: unlimited).
        resolution: ``head_rgb`` side in pixels.
        seed: BabyAI-EB world seed.
    """
    if gate not in GATES:
        raise ValueError(f"gate {gate!r} is not one of {sorted(GATES)}")
    outcomes = {}
    for subset in subsets:
        envs = [BabyAIEBEnv(subset, split=split, seed=seed, resolution=resolution) for _ in range(episodes)]
        env = MemoryControlEnv(envs, backbone, horizon=horizon, episodes="sequential", text_observation=False)
        td = env.reset()
        success: list[float | None] = [None] * episodes
        action = torch.full((episodes, 1), GATES[gate])
        while any(s is None for s in success):
            out = env.step(TensorDict({"action": action}, batch_size=[episodes]))["next"]
            for k in (out["done"].reshape(-1)).nonzero().reshape(-1).tolist():
                if success[k] is None:
                    success[k] = float(out["task_success"][k])
        outcomes[subset] = [int(won) for won in success]
        del td
    return outcomes


def teacher_agreement(
    backbone: Any, *, split: str, episodes: int, horizon: int | None = 8, resolution: int = 56, seed: int = 0
) -> dict[str, Any]:
    """Per subset, the share of the teacher's steps at which the agent's decoded action is the teacher's.

    The teacher (``teacher.py``) plays each episode with complete memory at ``horizon``; at every step the agent is
    shown the same observation, instruction and context. States are the teacher's, so this is the behaviour-cloning
    accuracy on val, without the compounding of the agent's own mistakes that success measures. ``"by_skill"``
    splits it by the teacher's skill (``navigate to``, ``pick up``, ...): the agreement on steps where the teacher
    used it and that skill's share of the steps; ``"right_skill"`` is the share where the agent chose the teacher's
    skill (right or wrong object), which separates choosing what to do from copying which object to do it to.
    """
    from memctrl.agent.teacher import demonstrations
    from memctrl.backbones.decoding import decode_plan
    from memctrl.envs.babyai.skills import parse_skill

    rates, rng = {}, np.random.default_rng(seed)
    counts, hits, same_skill = {}, {}, 0
    for subset in SUBSETS:
        env = BabyAIEBEnv(subset, split=split, seed=seed, resolution=resolution)
        demos = [
            demo
            for index in range(episodes)
            for demo in demonstrations(
                env, index, policy="complete", rate=1.0, horizon=horizon, action_noise=0.0, rng=rng
            )
        ]
        agree = 0
        for start in range(0, len(demos), 32):
            batch = demos[start : start + 32]
            texts, _ = backbone.act_and_embed(
                [d.observation for d in batch], [d.instruction for d in batch], [d.context for d in batch],
                [d.action_names for d in batch],
            )  # fmt: skip
            for text, demo in zip(texts, batch, strict=True):
                chosen = (decode_plan(text, demo.action_names) or [None])[0]
                agree += chosen == demo.action
                skill = parse_skill(demo.action)[0]
                counts[skill] = counts.get(skill, 0) + 1
                hits[skill] = hits.get(skill, 0) + (chosen == demo.action)
                same_skill += parse_skill(chosen)[0] == skill
        rates[subset] = agree / len(demos)
    rates["mean"] = sum(rates[s] for s in SUBSETS) / len(SUBSETS)
    total = sum(counts.values())
    rates["by_skill"] = {k: {"agreement": hits[k] / n, "share": n / total} for k, n in sorted(counts.items())}
    rates["right_skill"] = same_skill / total
    return rates


GOAL_KINDS = ("explore", "in view", "in memory only", "elsewhere")


def goal_recall(
    backbone: Any, *, split: str, episodes: int, horizon: int | None = 8, resolution: int = 56, seed: int = 0
) -> dict[str, Any]:
    """On the agent's own states, whether it knows what to do: the goal it states against the teacher's.

    The agent plays each subset's ``episodes`` with complete memory at ``horizon``, in lockstep (as DAgger plays
    them); the teacher labels every state the agent reaches with its goal. Each step is of one kind of teacher
    goal (:data:`GOAL_KINDS`): ``explore``; an object the goal names ``in view``; one only the memory shows (``in
    memory only``: the steps where reading the memory decides); or ``elsewhere``. Per kind: its ``share`` of the steps, ``recall`` (the
    agent states the teacher's goal), ``explores`` (it says "explore" instead) and, over the steps where it states
    the teacher's goal, ``action_given_goal`` (its action is the teacher's too) and ``sighting_given_goal`` (it
    also says the step the teacher's :func:`~memctrl.agent.teacher.sighting` gives; on ``explore`` steps there is
    none to say, so saying none counts). An agent trained without the reasoning step states no goal: every recall
    is 0; one trained without ``pretrain.sighting`` says no step: its ``sighting_given_goal`` is 0 but on
    ``explore``.
    """
    from memctrl.agent.teacher import backbone_actor, play_episodes, teacher_episode
    from memctrl.backbones.compact_prompts import stated_goal, stated_sighting
    from memctrl.envs.memory_env import first_action

    replies: dict[int, str] = {}  # id of the observation the agent answered -> its reply
    actor = backbone_actor(backbone, replies)

    counts = {kind: {"steps": 0, "recall": 0, "explores": 0, "action": 0, "seen": 0} for kind in GOAL_KINDS}
    for number, subset in enumerate(SUBSETS):
        games = [
            teacher_episode(BabyAIEBEnv(subset, split=split, seed=seed, resolution=resolution), index,
                            policy="complete", rate=1.0, horizon=horizon, action_noise=0.0,
                            rng=np.random.default_rng([seed, number, index]), played=True)
            for index in range(episodes)
        ]  # fmt: skip
        for demo in (demo for game in play_episodes(games, actor) for demo in game):
            reply = replies[id(demo.observation)]
            count, goal = counts[_goal_kind(demo)], stated_goal(reply)
            acted = first_action(reply, demo.action_names)  # what the actor executed
            count["steps"] += 1
            count["recall"] += goal == demo.goal
            count["explores"] += goal == "explore"
            count["action"] += goal == demo.goal and acted == demo.action
            count["seen"] += goal == demo.goal and stated_sighting(reply) == demo.seen
    total = sum(c["steps"] for c in counts.values())
    return {
        kind: {"share": c["steps"] / total, "recall": c["recall"] / max(1, c["steps"]),
               "explores": c["explores"] / max(1, c["steps"]), "action_given_goal": c["action"] / max(1, c["recall"]),
               "sighting_given_goal": c["seen"] / max(1, c["recall"])}
        for kind, c in counts.items()
    } | {"steps": total}  # fmt: skip


def _goal_kind(demo: Any) -> str:
    """Where the object of the teacher's goal is: :data:`GOAL_KINDS`."""
    if demo.goal == "explore":
        return "explore"
    if any(o["name"] in demo.goal for o in demo.observation["objects"]):
        return "in view"
    if any(o["name"] in demo.goal for entry in demo.context for o in entry.observation["objects"]):
        return "in memory only"
    return "elsewhere"


def main() -> None:
    """``python -m memctrl.agent.play --agent D/agent --split val --gate complete``: one line of JSON per gate."""
    import argparse
    import json
    import time

    from memctrl.backbones.hf import HFBackbone

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("--agent", required=True, help="a save_pretrained directory (D/agent)")
    parser.add_argument(
        "--split",
        choices=("train", "val", "eval"),
        default="val",
        help="val to choose settings, eval once at the end; train: the episodes it learned from (a fit no better "
        "there than on val is underfitting)",
    )
    parser.add_argument("--episodes", type=int, default=50, help="episodes per subset")
    parser.add_argument("--gates", nargs="*", choices=sorted(GATES), default=["complete", "none"])
    parser.add_argument("--horizon", type=int, default=8, help="entries handed to the agent; 0 = unlimited")
    parser.add_argument(
        "--describe-observation",
        choices=("true", "false"),
        default=None,
        help="override the trained setting (default: the agent's pretrain.json)",
    )
    parser.add_argument(
        "--options-from",
        default=None,
        help="a finished agent whose pretrain.json gives the play options (default: --agent's own); for a "
        "mid-training snapshot (<output_dir>/pretrain/val_agent), which has none",
    )
    parser.add_argument("--embedding-span", choices=("observation", "context"), default="observation")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument(
        "--agreement",
        action="store_true",
        help="also the per-step agreement with the teacher on its own states",
    )
    parser.add_argument(
        "--goals",
        action="store_true",
        help="also the goal the agent states on its own states against the teacher's, by where its object is",
    )
    parser.add_argument(
        "--against",
        type=Path,
        default=None,
        metavar="JSONL",
        help="another agent's output of this command on the same split, episodes and horizon: each gate's record "
        "adds this agent's success minus that one's, paired per episode, with a 95%% interval",
    )
    args = parser.parse_args()
    rivals = _records(args.against, parser) if args.against is not None else None
    torch.set_num_threads(args.threads)
    summary = Path(args.options_from or args.agent) / SUMMARY
    if not summary.is_file():
        parser.exit(2, f"error: {summary} does not exist: it records the options the agent plays with (prompt, "
                       f"image size, answer length). Pass a finished agent (<output_dir>/agent, "
                       f"memctrl/agent/shipped), or for a snapshot without it --options-from a finished agent "
                       f"of the same recipe\n")  # fmt: skip
    options = json.loads(summary.read_text())["backbone"]
    if args.describe_observation is not None:
        options["describe_observation"] = args.describe_observation == "true"
    backbone = HFBackbone(args.agent, **options, embedding_span=args.embedding_span)
    for gate in args.gates:
        start = time.perf_counter()
        outcomes = episode_outcomes(
            backbone, split=args.split, episodes=args.episodes, gate=gate, horizon=args.horizon or None,
            resolution=options["image_size"],
        )  # fmt: skip
        rates = rates_of(outcomes)
        record = {"split": args.split, "gate": gate, "horizon": args.horizon or None, **options}
        record |= {k: round(v, 3) for k, v in rates.items()} | {"seconds": round(time.perf_counter() - start)}
        if rivals is not None:
            record["minus_against"] = _paired_against(rivals, record, outcomes, args, parser)
        print(json.dumps(record | {"outcomes": outcomes}), flush=True)
    for wanted, key, measure in ((args.agreement, "teacher_agreement", teacher_agreement),
                                 (args.goals, "goal_recall", goal_recall)):  # fmt: skip
        if wanted:
            rates = measure(
                backbone, split=args.split, episodes=args.episodes, horizon=args.horizon or None,
                resolution=options["image_size"],
            )  # fmt: skip
            print(json.dumps({"split": args.split, key: _rounded(rates)}))


def _records(path: Path, parser: Any) -> list[dict[str, Any]]:
    """The gate records (lines with ``outcomes``) of an earlier run of this command, saved as JSON lines."""
    import json

    if not path.is_file():
        parser.exit(2, f"error: --against {path} does not exist: save this command's output there first\n")
    try:
        records = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    except json.JSONDecodeError as err:
        parser.exit(2, f"error: --against {path} is not this command's JSON lines ({err})\n")
    return [r for r in records if isinstance(r, dict) and "outcomes" in r]


def _paired_against(
    rivals: list[dict[str, Any]], record: dict[str, Any], outcomes: dict[str, list[int]], args: Any, parser: Any
) -> dict[str, Any]:
    """This agent's success minus the ``--against`` agent's under the same gate, split and horizon, episode by
    episode (``memctrl.metrics.pooled_paired_difference`` over one pair)."""
    from memctrl.metrics import pooled_paired_difference
    from memctrl.report import signed_difference

    same = [r for r in rivals if all(r.get(k) == record[k] for k in ("split", "gate", "horizon"))]
    sizes = {s: len(v) for s, v in outcomes.items()}
    if not same or {s: len(v) for s, v in same[-1]["outcomes"].items()} != sizes:
        played = sorted({(r.get("split"), r.get("gate"), r.get("horizon"),
                          len(next(iter(r["outcomes"].values()), []))) for r in rivals})  # fmt: skip
        parser.exit(2, f"error: --against {args.against} has no record of split {record['split']!r}, gate "
                       f"{record['gate']!r}, horizon {record['horizon']} over {args.episodes} episodes per subset "
                       f"{sorted(sizes)}; it has (split, gate, horizon, episodes): {played}\n")  # fmt: skip
    comparison = pooled_paired_difference([(outcomes, same[-1]["outcomes"])])
    return {"points": signed_difference(comparison), **comparison}


def _rounded(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    return round(value, 3)


if __name__ == "__main__":
    main()
