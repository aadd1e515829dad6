"""Counterfactual collection: what keeping one observation actually changes, measured by replaying its episode.

BabyAI-EB and the planner agent are deterministic given their seeds, so an episode played under a behaviour gate
can be played again with one keep decision b_t flipped. ``Δ_t = G(keep at t) − G(discard at t)`` is the
difference of the two episodes' returns (undiscounted, the run's reward ``R = r + 1[a valid]``, weighted as in
``reward:``); the prefix before t is shared, so Δ_t is what the decision alone changed.

Common random numbers make the two branches comparable:

- the behaviour gate keeps at step s when ``u_s < p_s`` (``p_s``: a fixed rate, or the head's keep probability),
  with the uniforms ``u_s`` drawn once per episode and shared by every branch of it;
- the agent is reseeded before each call from ``(seed, episode, step)`` (``Backbone.reseed``), so both branches
  meet the same draws at every step, whatever happened before.

Every decision of the factual episode is branched (no sampling). A branch starts either from a ``deepcopy``
snapshot of the env taken at that step (``branch="snapshot"``) or, for a simulator that cannot be copied, by
resetting it and replaying the shared prefix with the agent's outputs cached from the factual run, so the agent
is not called on the prefix (``branch="replay"``). ``stop_on_rejoin`` ends a branch as soon as it has rejoined
the factual run: the same actions with the same validity since t (so the same env state) and the same entries
in the agent's context window (so the same agent input); from there on both runs are identical, and the
factual return finishes the branch. Both choices give the same Δ for every decision
(``tests/test_counterfactual.py``); ``benchmarks/counterfactual_cost.py`` measures what each costs.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch
from tensordict import TensorDict

from memctrl.backbones.decoding import decode_plan
from memctrl.branching import BRANCHES
from memctrl.envs.babyai.skills import SKILL_KINDS, parse_skill
from memctrl.envs.memory_env import EMPTY_PLAN, paper_reward
from memctrl.labels import names_object
from memctrl.memory import MemoryBank, MemoryEntry, cut_to_horizon, play_memory_step

# (D,) embedding -> keep probability p_t of the behaviour gate.
KeepProbability = Callable[[torch.Tensor], float]


def random_behaviour(rate: float) -> KeepProbability:
    """The behaviour gate that keeps each step with probability ``rate``."""
    return lambda embedding: rate


def head_behaviour(head: torch.nn.Module) -> KeepProbability:
    """The behaviour gate that samples the head μ: keep with probability ``sigmoid(μ(e))``."""

    def keep_probability(embedding: torch.Tensor) -> float:
        with torch.no_grad():
            return float(torch.sigmoid(head(embedding[None])).item())

    return keep_probability


@dataclass
class Step:
    """One agent step of an episode: the agent's output (cached for replays) and what followed."""

    response: str
    action: str
    embedding: torch.Tensor  # (D,)
    keep: bool
    reward: float
    valid: bool
    context_steps: tuple[int, ...]  # steps of the entries in the agent's context window at this step
    kind: dict[str, float] = field(default_factory=dict)


@dataclass
class Episode:
    """A played episode: its steps, return, and (snapshot branching) the env before each step."""

    index: int
    episode_id: int
    uniforms: torch.Tensor  # (max_steps,)
    steps: list[Step]
    success: bool
    snapshots: list[Any] = field(default_factory=list)
    env_steps: int = 0
    agent_calls: int = 0

    @property
    def ret(self) -> float:
        return sum(step.reward for step in self.steps)


def agent_seed(seed: int, episode_id: int, step: int) -> int:
    """The agent's seed at ``step`` of episode ``episode_id``: the same in every branch (common random numbers)."""
    return int(np.random.SeedSequence([seed, episode_id, 0, step]).generate_state(1)[0])


def gate_uniforms(seed: int, episode_id: int, max_steps: int) -> torch.Tensor:
    """The behaviour gate's ``(max_steps,)`` uniforms of episode ``episode_id``, shared by all its branches."""
    generator = np.random.default_rng(np.random.SeedSequence([seed, episode_id, 1]))
    return torch.from_numpy(generator.random(max_steps)).float()


# The kinds of step of the counterfactual diagnostic table (docs/counterfactual.md), as 0/1 flags, plus the
# action's kind: an index into ACTION_KINDS (its last entry: no action or one of another env).
STEP_FLAGS = ("first", "instruction_object", "new_object", "invalid")
ACTION_KINDS = (*SKILL_KINDS, "other")


def step_kind(observation: dict[str, Any], context: Sequence[Any], action: str, valid: bool, instruction: str, *,
              first: bool) -> dict[str, float]:  # fmt: skip
    """What kind of step this is: the first; a view of an object the instruction names; a view of an object no
    context entry shows; an invalid action; and the action's kind (``ACTION_KINDS`` index)."""
    shown = {obj["name"] for entry in context for obj in entry.observation.get("objects", ())}
    names = [obj["name"] for obj in observation.get("objects", ())]
    kind = parse_skill(action)[0]
    return {
        "first": float(first),
        "instruction_object": float(any(names_object(instruction, name) for name in names)),
        "new_object": float(any(name not in shown for name in names)),
        "invalid": float(not valid),
        "action_kind": float(ACTION_KINDS.index(kind) if kind else len(ACTION_KINDS) - 1),
    }


class CounterfactualCollector:
    """Plays episodes under a behaviour gate and measures Δ_t for every keep decision by branching.

    Args:
        env: one embodied env (``BabyAIEBEnv`` or an EmbodiedBench adapter).
        backbone: the frozen agent (its ``reseed`` restarts its randomness).

    Keyword Args:
        horizon: the most memory entries handed to the agent (``None``: unlimited).
        memory_rule: tell the env what the context holds (BabyAI-EB's memory rule; ``play_memory_step``).
        reward: keyword arguments of ``paper_reward`` (``success_weight``, ``valid_weight``, ``valid_offset``).
        branch: ``"snapshot"`` (deepcopy the env at every step) or ``"replay"`` (reset and replay the prefix).
        stop_on_rejoin: end a branch once it has rejoined the factual run.
        seed: seeds the gate's uniforms and the agent's per-step draws.
        max_steps: the length of each episode's uniform vector (at least the env's step limit).

    Examples:
        >>> from memctrl.envs.babyai import BabyAIEBEnv
        >>> from memctrl.envs.babyai.planner import PlannerBackbone
        >>> collector = CounterfactualCollector(BabyAIEBEnv(render=False), PlannerBackbone(), horizon=8)
        >>> episode = collector.play(0, random_behaviour(0.4))
        >>> len(collector.deltas(episode, random_behaviour(0.4))) == len(episode.steps)
        True
    """

    def __init__(
        self,
        env: Any,
        backbone: Any,
        *,
        horizon: int | None = None,
        memory_rule: bool = True,
        reward: dict[str, float] | None = None,
        branch: Literal["snapshot", "replay"] = "snapshot",
        stop_on_rejoin: bool = False,
        seed: int = 0,
        max_steps: int = 64,
    ) -> None:
        if branch not in BRANCHES:
            raise ValueError(f"branch must be one of {BRANCHES}, got {branch!r}")
        self.env = env
        self.backbone = backbone
        self.horizon = horizon
        self.memory_rule = memory_rule
        self.reward = reward or {}
        self.branch = branch
        self.stop_on_rejoin = stop_on_rejoin
        self.seed = seed
        self.max_steps = max_steps
        self.env_steps = 0  # totals over everything played, for the cost benchmark
        self.agent_calls = 0

    def play(self, index: int, gate: KeepProbability, *, episode_id: int | None = None) -> Episode:
        """The factual episode ``index`` under ``gate`` (with a snapshot before every step when branching so)."""
        episode_id = index if episode_id is None else episode_id
        episode = Episode(index, episode_id, gate_uniforms(self.seed, episode_id, self.max_steps), [], False)
        self._run(episode, gate, record=episode)
        return episode

    def deltas(self, episode: Episode, gate: KeepProbability) -> list[float]:
        """Δ_t = G(keep at t) − G(discard at t) for every step t of ``episode`` (played by ``play``)."""
        out = []
        for t, step in enumerate(episode.steps):
            branch_return = self._run(episode, gate, flip=t)
            out.append(episode.ret - branch_return if step.keep else branch_return - episode.ret)
        return out

    def replay(self, episode: Episode, gate: KeepProbability) -> Episode:
        """``episode`` played again from a reset with the agent called afresh (a replay must reproduce it)."""
        again = Episode(episode.index, episode.episode_id, episode.uniforms, [], False)
        self._run(again, gate, record=again)
        return again

    # -- one rollout -------------------------------------------------------------------------------------------

    def _run(self, factual: Episode, gate: KeepProbability, *, flip: int | None = None,
             record: Episode | None = None) -> float:  # fmt: skip
        """Play ``factual``'s episode from its start (``record``: into that episode), or as its branch with b_flip
        flipped. Returns the return of what was played."""
        # kept: the step index of each entry of the bank, which identifies it across branches.
        bank, kept, ret, t = MemoryBank(self.horizon), [], 0.0, 0
        if flip is not None and self.branch == "snapshot":
            # The env as it was before step flip, and the memory the factual run had built by then.
            env_before, observation, entries, kept_before = factual.snapshots[flip]
            env, bank.entries, kept, t = copy.deepcopy(env_before), list(entries), list(kept_before), flip
            ret = sum(step.reward for step in factual.steps[:flip])
        else:
            env = self.env
            observation = env.reset(episode_index=factual.index)
        instruction = env.episode_language_instruction
        done, info, on_track = False, {"task_success": 0.0}, True
        while not done:
            context, window = bank.context(), self._window(kept)
            if flip is not None and t <= flip:  # the shared prefix: the agent's output is the factual one
                response, action, embedding = (factual.steps[t].response, factual.steps[t].action,
                                               factual.steps[t].embedding)  # fmt: skip
            else:
                response, action, embedding = self._act(env, observation, instruction, context, factual, t)
                if record is not None:
                    record.agent_calls += 1
            if flip is None or t > flip:
                keep = bool(factual.uniforms[t] < gate(embedding))
            else:
                keep = factual.steps[t].keep != (t == flip)
            if record is not None and self.branch == "snapshot":
                record.snapshots.append((copy.deepcopy(env), observation, list(bank.entries), list(kept)))
            next_observation, _, done, info, kept_now = play_memory_step(
                env, bank, observation, action, keep, reasoning=response, memory_rule=self.memory_rule,
                embedding=embedding,
            )  # fmt: skip
            self.env_steps += 1
            valid = bool(info["last_action_success"])
            reward = paper_reward(float(info["task_success"]), float(valid), **self.reward)
            if record is not None:
                record.env_steps += 1
                record.steps.append(
                    Step(response, action, embedding, keep, reward, valid, window,
                         step_kind(observation, context, action, valid, instruction, first=t == 0))
                )  # fmt: skip
            if kept_now:
                kept.append(t)
            ret += reward
            if flip is not None and self.stop_on_rejoin and t >= flip:
                # Rejoined: the same actions with the same validity since the flip (so the same env state, the env
                # being deterministic) and the same entries in the agent's next context window.
                on_track = on_track and t + 1 < len(factual.steps) and not done
                on_track = on_track and (action, valid) == (factual.steps[t].action, factual.steps[t].valid)
                if on_track and self._window(kept) == factual.steps[t + 1].context_steps:
                    return ret + sum(step.reward for step in factual.steps[t + 1 :])
            observation, t = next_observation, t + 1
        if record is not None:
            record.success = bool(info["task_success"])
        return ret

    def _window(self, kept: list[int]) -> tuple[int, ...]:
        """The steps of the entries in the agent's context window (``kept`` runs in step with the bank)."""
        return tuple(cut_to_horizon(kept, self.horizon))

    def _act(self, env: Any, observation: dict[str, Any], instruction: str, context: Sequence[MemoryEntry],
             factual: Episode, t: int) -> tuple[str, str, torch.Tensor]:  # fmt: skip
        """One agent call, reseeded for step t of this episode: its response, the decoded action, the ``(D,)``
        embedding."""
        self.backbone.reseed(agent_seed(self.seed, factual.episode_id, t))
        names = list(env.language_skill_set)
        with torch.no_grad():
            responses, embeddings = self.backbone.act_and_embed(
                [observation], [instruction], [context], [names]
            )
        self.agent_calls += 1
        plan = decode_plan(responses[0], names)
        return responses[0], plan[0] if plan else EMPTY_PLAN, embeddings[0].float()


def collect_counterfactual_episodes(
    collector: CounterfactualCollector,
    gate: KeepProbability,
    *,
    num_episodes: int,
    seed: int = 0,
    episode_offset: int = 0,
    subset_id: int = 0,
    on_episode: Callable[[], None] | None = None,
) -> tuple[TensorDict, dict[str, float]]:
    """Play ``num_episodes`` random episodes of ``collector.env`` under ``gate`` and branch every decision.

    Each step becomes one sample: the embedding μ gated it by, ``delta`` (Δ_t), the label ``1[Δ_t > 0]`` and the
    weight ``|Δ_t|`` (a trainer may give the Δ_t = 0 steps a weight of its own). ``episode_offset + e`` numbers
    episode e (its common random numbers are drawn from it).

    Returns:
        a flat TensorDict of ``ExpertBuffer`` columns (``embedding_counterfactual`` (N, D);
        ``label_counterfactual`` / ``weight_counterfactual`` / ``delta`` / ``keep`` / ``valid`` / the
        ``STEP_FLAGS`` (N, 1) floats; ``action_kind`` / ``episode_id`` / ``step`` / ``subset_id`` (N, 1) ints),
        and the factual episodes' statistics (success, keep rate, fraction of decisions with Δ ≠ 0).
    """
    rng = np.random.default_rng(seed)
    embeddings, rows, successes = [], [], 0
    for e in range(num_episodes):
        episode = collector.play(int(rng.integers(collector.env.number_of_episodes)), gate,
                                 episode_id=episode_offset + e)  # fmt: skip
        successes += episode.success
        for t, (step, delta) in enumerate(zip(episode.steps, collector.deltas(episode, gate), strict=True)):
            embeddings.append(step.embedding)
            rows.append({"delta": delta, "label_counterfactual": float(delta > 0),
                         "weight_counterfactual": abs(delta),
                         "keep": float(step.keep), "valid": float(step.valid), **step.kind,
                         "episode_id": episode_offset + e, "step": t, "subset_id": subset_id})  # fmt: skip
        if on_episode is not None:
            on_episode()
    ints = ("action_kind", "episode_id", "step", "subset_id")
    columns = {key: torch.tensor([[row[key]] for row in rows], dtype=torch.int64 if key in ints else torch.float32)
               for key in (rows[0] if rows else ())}  # fmt: skip
    dim = collector.backbone.embedding_dim
    data = TensorDict({"embedding_counterfactual": torch.stack(embeddings) if rows else torch.zeros(0, dim),
                       **columns}, batch_size=[len(rows)])  # fmt: skip
    stats = {
        "episodes": float(num_episodes),
        "success": successes / max(1, num_episodes),
        "keep_rate": float(data["keep"].mean()) if rows else 0.0,
        "nonzero_delta": float((data["delta"] != 0).float().mean()) if rows else 0.0,
        "samples": float(len(rows)),
    }
    return data, stats


def delta_table(data: TensorDict) -> list[dict[str, Any]]:
    """Mean Δ by kind of step (``STEP_FLAGS``, then each of ``ACTION_KINDS``): what the environment says is
    worth remembering. One row per kind with its count, mean Δ, and the fractions with Δ > 0 and Δ < 0."""
    delta = data["delta"].reshape(-1)  # (N,)
    masks = {"all": torch.ones_like(delta, dtype=torch.bool)}
    masks |= {flag: data[flag].reshape(-1) > 0.5 for flag in STEP_FLAGS}
    masks |= {f"action: {kind}": data["action_kind"].reshape(-1) == i for i, kind in enumerate(ACTION_KINDS)}
    # A kind with no step has no mean: None (JSON null), not NaN, which strict JSON readers refuse.
    return [{"kind": name, "count": int(mask.sum()),
             "mean_delta": float(delta[mask].mean()) if mask.any() else None,
             "positive": float((delta[mask] > 0).float().mean()) if mask.any() else None,
             "negative": float((delta[mask] < 0).float().mean()) if mask.any() else None}
            for name, mask in masks.items()]  # fmt: skip
