"""A custom frozen agent: a keyword agent implementing the ``Backbone`` protocol, played and trained on.

``memctrl.backbones.base.Backbone`` is what ``MemoryControlEnv`` needs from the frozen agent M: an ``embedding_dim``,
two flags saying what the embedding reads, ``act`` / ``act_and_embed`` returning EmbodiedBench-style JSON (decoded
by action *name* with ``memctrl.backbones.decoding.decode_plan``), ``embed``, the μ_Simple question
``should_keep`` / ``should_keep_batch``, and ``reseed``. ``KeywordAgent`` fills it in without a model: it acts on
the words of the instruction and of the descriptions it is shown (the current view and the memory context), and
embeds them as a signed hashed bag of words.

The example

1. plays it on BabyAI-EB inside ``MemoryControlEnv`` (through ``memctrl.evaluation.evaluate_gate``, which accepts any
   backbone) with no memory and with complete memory: BabyAI-EB only lets an agent navigate to what it sees now
   or holds in its context, so memory matters to it as it does to the planner stand-in;
2. trains a memory head μ on it online for the toy config's ``online.iterations``: ``MemoryControlEnv`` +
   torchrl's ``Collector`` (``collectors.online.make_online_collector``) + ``losses.MemoryReinforceLoss``.
   ``memctrl.train.train(cfg)`` builds its agent from ``cfg.backbone`` and takes no backbone object, so the loop
   of ``memctrl.pipeline.run_reinforce`` is spelled out here.

Run:
    python examples/custom_agent.py
"""

from __future__ import annotations

import itertools
import json
import re
import tempfile
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from hydra import compose, initialize_config_dir

from collectors.online import make_online_collector, shutdown_collector
from losses import MemoryReinforceLoss
from memctrl.backbones.base import Backbone
from memctrl.backbones.decoding import decode_plan
from memctrl.envs.babyai import BabyAIEBEnv
from memctrl.evaluation import evaluate_gate
from memctrl.factories import make_memory_env
from memctrl.gates import make_gate
from memctrl.heads import MemoryHead, make_memory_actor
from memctrl.memory import MemoryEntry
from memctrl.metrics import summarize

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
_WORD = re.compile(r"[a-z]+")
_VERBS = ("pick up", "open", "go to", "put")  # the instruction clause's verb decides the last action
_DOOR = re.compile(
    r"the (\w+ door) \((\w+)\)( ahead, 1 steps)?"
)  # a door in a description, its state, if next


class KeywordAgent(Backbone):
    """A frozen agent that matches words: the first object the instruction names is its goal.

    Acting: when the goal is ahead one step away, it picks it up or opens it (as the instruction's verb says; a
    "go to" is done by then); when the goal shows in the view or any context entry's description, it navigates to
    it; otherwise it explores: it turns left to look around, then heads for, opens and goes through a door in view
    that its context does not show it has gone through already. It reads only the first clause of an instruction,
    so it fails multi-goal tasks: it is a stand-in, not a planner.

    Embedding: each word and word pair of the instruction, the view's description and (``embeds_action``) the
    proposed action adds ±1 at a position given by its CRC-32, normalised to unit length. CRC-32, not ``hash()``,
    so the embedding is the same in every process (``hash`` of a str is salted per interpreter).

    Keyword Args:
        embedding_dim: D, the embedding size.

    Examples:
        >>> agent = KeywordAgent(embedding_dim=16)
        >>> names = ["turn left", "navigate to the red ball", "pick up the red ball"]
        >>> view = {"description": "You see the red ball on your left, 3 steps away.", "env_step": 0}
        >>> decode_plan(agent.act(view, "pick up the red ball", [], names), names)
        ['navigate to the red ball']
        >>> agent.embed(view, "pick up the red ball").shape
        torch.Size([16])
    """

    embeds_context = False
    embeds_action = True

    def __init__(self, *, embedding_dim: int = 64) -> None:
        self.embedding_dim = embedding_dim

    def embed(
        self,
        observation: dict[str, Any],
        instruction: str,
        context: Sequence[MemoryEntry] = (),
        action: str | None = None,
        *,
        action_names: Sequence[str] | None = None,
    ) -> torch.Tensor:
        words = _WORD.findall(f"{instruction} {observation.get('description', '')} {action or ''}".lower())
        out = torch.zeros(self.embedding_dim)  # (D,)
        for token in words + [f"{a} {b}" for a, b in zip(words, words[1:], strict=False)]:
            code = zlib.crc32(token.encode())
            out[code % self.embedding_dim] += 1.0 if code >> 31 else -1.0
        return out / out.norm().clamp_min(1e-8)

    def act(
        self,
        observation: dict[str, Any],
        instruction: str,
        context: Sequence[MemoryEntry],
        action_names: Sequence[str],
    ) -> str:
        return self._respond(observation, instruction, context, list(action_names))[0]

    def act_and_embed(
        self,
        observations: Sequence[dict[str, Any]],
        instructions: Sequence[str],
        contexts: Sequence[Sequence[MemoryEntry]],
        action_names: Sequence[Sequence[str]],
    ) -> tuple[list[str], torch.Tensor]:
        responses, embeddings = [], []
        for o, i, c, names in zip(observations, instructions, contexts, action_names, strict=True):
            response, action = self._respond(o, i, c, list(names))
            responses.append(response)
            embeddings.append(self.embed(o, i, c, action))
        return responses, torch.stack(embeddings)  # (B,), (B, D)

    def should_keep(
        self, observation: dict[str, Any], instruction: str, context: Sequence[MemoryEntry]
    ) -> bool:
        """μ_Simple: keep a view that shows something the instruction names."""
        shown = observation.get("description", "").lower()
        return any(name in shown for name in _named_objects(instruction))

    def reseed(self, seed: int) -> None:
        pass  # deterministic: no sampling randomness to restart

    def _respond(
        self, observation: dict[str, Any], instruction: str, context: Sequence[MemoryEntry], names: list[str]
    ) -> tuple[str, str]:
        """The response in EmbodiedBench's JSON shape, and the action it names."""
        action, why = self._choose(observation, instruction, context, names)
        response = {
            "visual_state_description": observation.get("description", ""),
            "reasoning_and_reflection": why,
            "language_plan": action,
            "executable_plan": [{"action_id": names.index(action), "action_name": action}],
        }
        return json.dumps(response), action

    def _choose(
        self, observation: dict[str, Any], instruction: str, context: Sequence[MemoryEntry], names: list[str]
    ) -> tuple[str, str]:
        """The action and a one-line reason."""
        view = observation.get("description", "").lower()
        targets = [n for n in _named_objects(instruction) if f"navigate to the {n}" in names]
        if targets:
            goal = targets[0]
            verb = _verb_before(instruction.lower(), goal)
            verb = "pick up" if verb == "put" else verb  # "put the X next to the Y" starts by picking X up
            if f"the {goal} ahead, 1 steps away" in view and f"{verb} the {goal}" in names:
                return f"{verb} the {goal}", f"the {goal} is right ahead"
            seen = [view] + [entry.observation.get("description", "").lower() for entry in context]
            if any(f"the {goal}" in text for text in seen):
                return f"navigate to the {goal}", f"I have seen the {goal}"
        # Exploring: doors the context says were gone through already are left alone, and so are locked ones.
        passed = {entry.action.removeprefix("go through the ") for entry in context}
        for door, state, ahead in _DOOR.findall(view):
            if door in passed or state == "locked":
                continue
            if ahead or observation.get("env_step", 0) >= 3:  # right ahead, or after looking around
                if state == "open":
                    return f"go through the {door}", "exploring the next room"
                return (f"open the {door}" if ahead else f"navigate to the {door}"), "exploring: a door"
        return "turn left", "exploring: looking around"


def _named_objects(instruction: str) -> list[str]:
    """The "colour type" pairs an instruction names, in order."""
    return re.findall(r"\b(\w+ (?:ball|box|key|door))\b", instruction.lower())


def _verb_before(instruction: str, goal: str) -> str:
    clause = instruction[: instruction.index(goal)].rsplit(",", 1)[-1]
    found = [(clause.rfind(verb), verb) for verb in _VERBS if verb in clause]
    return max(found)[1] if found else "go to"


def main(output_dir: str | Path | None = None) -> dict[str, Any]:
    """Play ``KeywordAgent`` on BabyAI-EB with no and complete memory, then train μ on it for a few iterations.

    Returns the success and kept fraction of each gate, the decoded actions of one episode with that episode's
    action names, and the training's per-iteration metrics with each head parameter's largest change.
    """
    with tempfile.TemporaryDirectory() as tmp:
        with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
            cfg = compose(config_name="toy", overrides=[f"output_dir={output_dir or tmp}"])
        agent = KeywordAgent()  # isinstance(agent, Backbone) holds: the protocol is runtime-checkable
        out: dict[str, Any] = {"gates": {}}
        for name in ("none", "complete"):
            records = evaluate_gate(cfg, make_gate(name), agent, subsets=list(cfg.subsets),
                                    num_episodes=cfg.eval.episodes)  # fmt: skip
            summary = summarize(records, list(cfg.subsets))
            out["gates"][name] = {
                "success": summary["success"]["avg"],
                "kept_fraction": summary["kept_fraction"],
            }
            print(
                f"{name:>8} memory: success {summary['success']['avg']:.2f} over {summary['episodes']} episodes"
            )
        out["episode"] = play_one_episode(agent)
        out["training"] = train_head(cfg, agent)
    return out


def play_one_episode(agent: KeywordAgent, subset: str = "base", index: int = 0) -> dict[str, Any]:
    """One BabyAI-EB episode with everything kept: what the agent said, decoded, and the episode's action names."""
    env = BabyAIEBEnv(subset, render=False)
    observation, context, done = env.reset(index), [], False
    actions = []
    while not done:
        response = agent.act(observation, env.episode_language_instruction, context, env.language_skill_set)
        action = decode_plan(response, env.language_skill_set)[0]
        next_observation, _, done, info = env.step(action, context=[e.observation for e in context])
        context.append(MemoryEntry(observation, action, info["env_feedback"], observation["env_step"]))
        actions.append(action)
        observation = next_observation
    runs = ", ".join(f"{a} x{len(list(g))}" for a, g in itertools.groupby(actions))
    print(f"{env.episode_language_instruction!r}: {runs} -> success {info['task_success']:.0f}")
    return {"actions": actions, "action_names": list(env.language_skill_set), "success": info["task_success"]}


def train_head(cfg: Any, agent: KeywordAgent) -> dict[str, Any]:
    """REINFORCE on μ over ``cfg.online.iterations`` batches of complete train-split episodes played by ``agent``."""
    torch.manual_seed(cfg.seed)
    env = make_memory_env(cfg, backbone=agent, eval_set=list(cfg.subsets), split="train",
                          text_observation=False, seed=cfg.seed)  # fmt: skip
    head = MemoryHead(agent.embedding_dim, hidden_dim=cfg.offline.hidden_dim)
    before = {name: p.detach().clone() for name, p in head.named_parameters()}
    actor = make_memory_actor(head)
    loss_module = MemoryReinforceLoss(actor, gamma=cfg.online.gamma, baseline=cfg.online.baseline,
                                      normalize_advantage=cfg.online.normalize_advantage,
                                      entropy_coeff=cfg.online.entropy_coeff)  # fmt: skip
    optimizer = torch.optim.Adam(loss_module.parameters(), lr=cfg.online.lr)
    collector = make_online_collector(
        env, actor, episodes_per_batch=cfg.online.episodes_per_batch, seed=cfg.seed
    )
    log = []
    try:
        for iteration, batch in enumerate(collector):
            if iteration >= cfg.online.iterations:
                break
            losses = loss_module(batch)
            optimizer.zero_grad()
            (losses["loss_actor"] + losses["loss_entropy"]).backward()
            optimizer.step()
            collector.update_policy_weights_()
            done = batch["next", "done"].reshape(-1)
            log.append({"loss_actor": losses["loss_actor"].item(), "keep_rate": batch["action"].mean().item(),
                        "success": batch["next", "task_success"].reshape(-1)[done].mean().item()})  # fmt: skip
            print(f"iteration {iteration}: " + ", ".join(f"{k} {v:.3f}" for k, v in log[-1].items()))
    finally:
        shutdown_collector(collector)
    change = {name: (p.detach() - before[name]).abs().max().item() for name, p in head.named_parameters()}
    print(f"smallest largest-change over μ's {len(change)} parameter tensors: {min(change.values()):.2e}")
    return {"iterations": log, "parameter_change": change}


if __name__ == "__main__":
    main()
