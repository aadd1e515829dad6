"""``MemoryControlEnv``: the memory-control MDP of MemCtrl as a batched torchrl ``EnvBase``.

Each of the B sub-episodes wraps an embodied env, the shared frozen backbone and a memory bank C. At time t the
observation is the backbone's embedding of O_c (plus its description as non-tensor data) and the action is
b ∈ {0, 1}. Inside ``_step``, for every sub-episode:

1. the agent's response to O_c under the context c = F(C, I) (computed when O_c arrived) is decoded by action
   name into a; an empty or unreadable plan is handed to the env as ``EMPTY_PLAN``, with the raw response as
   ``reasoning`` (EmbodiedBench adapters end the episode on an empty plan, as EmbodiedBench does);
2. ``play_memory_step``: the embodied env executes a, told what the context holds (BabyAI-EB's memory rule), and
   ``update_memory`` applies C' = C ∪ {(O_c, a)} iff b = 1;
4. the reward is ``paper_reward``: R = w_r · r + w_v · 1[a valid] (the paper's R = r + 1[a ∈ A]).

Then one batched ``act_and_embed`` over the still-running sub-episodes gives the next observations' responses and
embeddings, so a real MLLM runs one prefill per env step for both a and μ's input.

``loop`` says when the agent is asked. ``"memctrl"`` (the default) asks it at every env step and executes the
first action of its plan. ``"eb"`` is EmbodiedBench's evaluator (``EB_AlfredEvaluator.evaluate``): the plan runs
open loop, and the agent is asked again only when the plan is used up or an action failed (an unreadable plan is a
failed step with no env step, so the agent is asked again at once; an empty plan ends the episode). The MDP step
is the same in both, one action handed to the env, so μ decides b on every executed step's observation and every
gate works unchanged; while a plan lasts, μ's input comes from ``backbone.embed``, an embed-only call.

Two more observation keys let the baselines be plain policies: ``max_similarity`` (cosine similarity of the
embedding to the closest kept entry, for the novelty gate), ``agent_keep`` (the agent's own yes/no, for μ_Simple;
computed only when ``ask_agent_keep``), ``rule_keep`` (``memctrl.gates.keep_rule`` on what the agent can know) and
``first_step``. The final observation of an episode carries a zero embedding: nothing reads it (returns are
Monte-Carlo over complete episodes).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
import torch
from tensordict import NonTensorStack, TensorDict, TensorDictBase
from torchrl.data import Binary, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase

from memctrl.backbones.base import Backbone
from memctrl.backbones.decoding import decode_plan
from memctrl.gates import keep_rule
from memctrl.memory import MemoryBank, play_memory_step

EMPTY_PLAN = ""  # handed to the embodied env when no valid action was decoded; the env says what it costs


def first_action(response: str, action_names: Sequence[str]) -> str:
    """The action a response's plan starts with, decoded by name; :data:`EMPTY_PLAN` (an invalid action, as this
    env plays it) when no action can be read."""
    plan = decode_plan(response, list(action_names))
    return plan[0] if plan else EMPTY_PLAN


# When the agent is asked for a plan: at every env step (MemCtrl's), or as EmbodiedBench's evaluator asks.
CONTROL_LOOPS = ("memctrl", "eb")


def paper_reward(
    task_success: float,
    action_valid: float,
    *,
    success_weight: float = 1.0,
    valid_weight: float = 1.0,
    valid_offset: float = 0.0,
) -> float:
    """The paper's reward ``R(r, a) = r + 1[a ∈ A]``, each term weighted.

    ``valid_offset`` shifts the dense term to ``1[a ∈ A] − valid_offset``. Summed over an episode the literal
    +1 per valid step pays for long episodes (30 valid steps that fail outscore 8 that succeed), so the
    default config sets it to 1: 0 for a valid action, −1 for an invalid one, the "negative dense reward on
    invalid actions" of the paper's Figure 6.
    """
    return success_weight * task_success + valid_weight * (action_valid - valid_offset)


class MemoryControlEnv(EnvBase):
    """Batched memory-control env: action b (keep the current observation?), observation the embedding.

    Args:
        envs: B embodied envs (``BabyAIEBEnv`` or an EmbodiedBench adapter), one per sub-episode.
        backbone: the frozen agent, shared by all sub-episodes.

    Keyword Args:
        horizon: the most memory entries handed to the agent (``None``: unlimited).
        episodes: ``"sequential"`` plays episode 0, 1, 2, … across the batch (evaluation);
            ``"random"`` draws episode indices from a seeded generator (training).
        group_size: with ``"random"``, sub-episodes ``k`` in blocks of ``group_size`` (``k // group_size``) play
            the same sequence of episodes: the j-th episode of each member of a block is the same one. With
            ``group_size > 1`` every observation carries ``episode_group``, an id shared by exactly those
            rollouts of one episode, so a loss can compare them (``MemoryReinforceLoss(baseline="loo")``). The
            members of a block must be envs of the same subset (``memctrl.factories.make_memory_env`` arranges it).
        memory_rule: tell the embodied env what the context holds (BabyAI-EB's rule that one can only navigate
            to what one has seen); ``False`` hands it nothing and the rule is off.
        ask_agent_keep: compute ``agent_keep`` (one extra agent call per step; only μ_Simple needs it).
        text_observation: also carry each observation's ``description`` as non-tensor data. The text costs about
            a quarter of the pipeline's CPU time with the planner agent (``benchmarks/pipeline_overhead.py``), and
            nothing learns from it, so online training leaves it out (``collector.text_observation``).
        success_weight, valid_weight, valid_offset: the reward's weights and dense offset (``paper_reward``).
        loop: when the agent is asked for a plan (``env.loop``). ``"memctrl"``: at every env step; the first
            action of the plan is executed and the rest dropped. ``"eb"``: as EmbodiedBench's evaluator, each
            sub-episode executes its plan open loop, one action per MDP step, and the agent is asked (one batched
            ``act_and_embed`` over those sub-episodes) only at an episode's start, when the plan is used up, and
            after an action failed (``last_action_success == 0``, an unreadable plan's ``-1`` included). While
            the plan lasts the agent is not asked; μ still reads the new observation's embedding, from the
            backbone's embed-only call ``embed(observation, instruction, context, next action)``, one call per
            sub-episode (``HFBackbone``: one prefill and no generation, against ``act_and_embed``'s prefill
            plus up to ``max_new_tokens`` of decoding). Each step's info records ``planner_call``, so the result
            files' ``planner_steps`` counts planner calls, as EmbodiedBench's do.
        seed: seeds the random episode order.

    Examples:
        >>> from memctrl.envs.babyai import BabyAIEBEnv
        >>> from memctrl.envs.babyai.planner import PlannerBackbone
        >>> env = MemoryControlEnv([BabyAIEBEnv(render=False) for _ in range(2)], PlannerBackbone(), horizon=4)
        >>> env.rollout(3)["embedding"].shape
        torch.Size([2, 3, 336])
    """

    def __init__(
        self,
        envs: Sequence[Any],
        backbone: Backbone,
        *,
        horizon: int | None = None,
        episodes: Literal["sequential", "random"] = "random",
        group_size: int = 1,
        memory_rule: bool = True,
        ask_agent_keep: bool = False,
        text_observation: bool = True,
        success_weight: float = 1.0,
        valid_weight: float = 1.0,
        valid_offset: float = 0.0,
        loop: Literal["memctrl", "eb"] = "memctrl",
        seed: int = 0,
    ) -> None:
        if episodes not in ("sequential", "random"):
            raise ValueError(f"episodes must be 'sequential' or 'random', got {episodes!r}")
        if loop not in CONTROL_LOOPS:
            raise ValueError(f"loop={loop!r} is not one of {list(CONTROL_LOOPS)}")
        if not envs:
            raise ValueError("MemoryControlEnv needs at least one embodied env")
        batch = len(envs)
        if not isinstance(group_size, int) or group_size < 1 or batch % group_size:
            raise ValueError(
                f"group_size must be a positive int that divides the {batch} sub-episodes, got {group_size!r}"
            )
        super().__init__(batch_size=torch.Size([batch]))
        self.envs = list(envs)
        self.backbone = backbone
        self.banks = [MemoryBank(horizon) for _ in envs]
        self.episodes = episodes
        self.group_size = group_size
        self.memory_rule = memory_rule
        self.ask_agent_keep = ask_agent_keep
        self.text_observation = text_observation
        self.success_weight = success_weight
        self.valid_weight = valid_weight
        self.valid_offset = valid_offset
        self.loop = loop
        self._set_seed(seed)
        dim = backbone.embedding_dim
        self._observations: list[dict[str, Any] | None] = [None] * batch
        self._responses: list[str] = [EMPTY_PLAN] * batch
        self._actions: list[str] = [EMPTY_PLAN] * batch  # each response decoded by name, once, in _refresh
        # loop="eb": the rest of each sub-episode's plan after the action in _actions (always empty with
        # "memctrl"); and whether that action came from a planner call at this observation.
        self._plans: list[list[str]] = [[] for _ in envs]
        self._planned = [True] * batch
        # The current observation of every sub-episode: the embedding as one tensor, the rest as Python lists
        # (per-row writes into tensors cost more than the planner's whole step); _output packs them.
        self._embedding = torch.zeros(batch, dim)  # (B, D)
        self._max_similarity = [-1.0] * batch
        # Unit-norm embeddings of every entry each bank holds, (n_k, D), kept in step with update_memory: the
        # novelty gate's max cosine similarity is then one mat-vec per step instead of a restack of the bank.
        self._kept_units = [torch.zeros(0, dim) for _ in envs]
        self._unit = [torch.zeros(dim) for _ in envs]  # the current embedding, unit norm
        self._agent_keep = [0.0] * batch
        self._rule_keep = [0.0] * batch
        self._first_step = [1.0] * batch
        self._episode_index = [0] * batch
        self._episode_group = [0] * batch
        self._task_success = [0.0] * batch
        self._action_valid = [1.0] * batch
        self._descriptions = [""] * batch
        # Per sub-episode: the step infos of the running episode, and of the last finished one (for
        # EmbodiedBench's per-episode result files).
        self._infos: list[list[dict[str, Any]]] = [[] for _ in envs]
        self._started = [0.0] * batch
        self.finished_infos: list[list[dict[str, Any]]] = [[] for _ in envs]
        self.observation_spec = Composite(
            embedding=Unbounded((batch, dim)),
            max_similarity=Unbounded((batch, 1)),
            agent_keep=Unbounded((batch, 1)),
            rule_keep=Unbounded((batch, 1)),
            first_step=Unbounded((batch, 1)),
            episode_index=Unbounded((batch, 1), dtype=torch.int64),
            task_success=Unbounded((batch, 1)),
            action_valid=Unbounded((batch, 1)),
            shape=(batch,),
        )
        if text_observation:
            self.observation_spec["description"] = NonTensor(shape=(batch,), example_data="")
        if group_size > 1:  # only the leave-one-out baseline reads it; one column less costs less
            self.observation_spec["episode_group"] = Unbounded((batch, 1), dtype=torch.int64)
        self.action_spec = Binary(n=1, shape=(batch, 1), dtype=torch.float32)
        self.reward_spec = Unbounded((batch, 1))

    # -- torchrl hooks ---------------------------------------------------------------------------------------

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        if tensordict is not None and "_reset" in tensordict.keys():
            indices = tensordict["_reset"].reshape(-1).nonzero().squeeze(-1).tolist()
        else:
            indices = list(range(self.batch_size[0]))
        for k in indices:
            index, self._episode_group[k] = self._pick_episode(k)
            self._observations[k] = self.envs[k].reset(episode_index=index)
            self.banks[k].clear()
            self._kept_units[k] = self._kept_units[k][:0]
            self._plans[k] = []
            self._infos[k] = []
            self._started[k] = time.perf_counter()
            self._episode_index[k] = index
            self._task_success[k] = 0.0
            self._action_valid[k] = 1.0
            self._first_step[k] = 1.0
        self._refresh(indices)
        return self._output()

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        keep = (tensordict["action"].reshape(-1) > 0.5).tolist()  # (B,) as bools
        batch = self.batch_size[0]
        reward, done = [0.0] * batch, [False] * batch
        running = []
        for k in range(batch):
            next_observation, env_reward, env_done, info, kept = play_memory_step(
                self.envs[k], self.banks[k], self._observations[k], self._actions[k], keep[k],
                reasoning=self._responses[k], memory_rule=self.memory_rule, embedding=self._embedding[k].clone(),
            )  # fmt: skip
            elapsed = time.perf_counter() - self._started[k]
            self._infos[k].append({"episode_elapsed_seconds": elapsed, **info, "reward": float(env_reward),
                                   "planner_call": self._planned[k]})  # fmt: skip
            valid = float(info["last_action_success"])
            if not valid:  # EmbodiedBench's evaluator: replan after a failed action (or a -1 plan)
                self._plans[k] = []
            if kept:
                self._kept_units[k] = torch.cat([self._kept_units[k], self._unit[k][None]])
            success = float(info["task_success"])
            reward[k] = paper_reward(
                success, valid, success_weight=self.success_weight, valid_weight=self.valid_weight,
                valid_offset=self.valid_offset,
            )  # fmt: skip
            self._task_success[k] = success
            self._action_valid[k] = valid
            self._observations[k] = next_observation
            self._first_step[k] = 0.0
            done[k] = bool(env_done)
            if env_done:
                self.finished_infos[k] = self._infos[k]
            else:
                running.append(k)
        for k in set(range(batch)) - set(running):
            self._embedding[k] = 0.0
            self._descriptions[k] = self._observations[k].get("description", "")
        self._refresh(running)
        out = self._output()
        out.update(
            {
                "reward": _column(reward),
                "done": _column(done, torch.bool),
                "terminated": _column(done, torch.bool),
            }
        )
        return out

    def play_from(self, index: int) -> None:
        """With ``episodes="sequential"``, the next episode any sub-episode starts is ``index`` (then ``index + 1``,
        ...): a viewer replays one chosen episode."""
        if self.episodes != "sequential":
            raise ValueError(f"play_from needs episodes='sequential'; this env draws {self.episodes!r} episodes")
        self._next_episode = int(index)

    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)
        self._next_episode = 0
        # episode_group ids: the seed in the high bits, so that worker processes (seeded apart) never share one.
        self._group_base = (0 if seed is None else int(seed) % 2**31) << 32
        self._block_draws: dict[int, list[tuple[int, int]]] = {}  # block -> its (episode index, group id)s
        # Episodes started per sub-episode: its place in its block's draws.
        self._resets = [0] * len(self.envs)

    # -- helpers ---------------------------------------------------------------------------------------------

    def _pick_episode(self, k: int) -> tuple[int, int]:
        """``(episode index, episode_group id)`` of sub-episode ``k``'s next episode."""
        n = int(self.envs[k].number_of_episodes)
        if self.episodes == "sequential":
            index = self._next_episode % n
            self._next_episode += 1
            return index, self._group_base + self._next_episode - 1
        draws = self._block_draws.setdefault(k // self.group_size, [])
        j, self._resets[k] = self._resets[k], self._resets[k] + 1
        if j == len(draws):  # the first member of the block to reach its j-th episode draws it
            draws.append((int(self._rng.integers(n)), self._group_base + self._next_episode))
            self._next_episode += 1
        return draws[j]

    def _refresh(self, indices: Sequence[int]) -> None:
        """The next action, embedding and gate inputs of the sub-episodes in ``indices``: one batched agent call
        for those that need a plan (all of them with ``loop="memctrl"``), the plan's next action and an
        embed-only call for the others."""
        if not indices:
            return
        observations = [self._observations[k] for k in indices]
        instructions = [self.envs[k].episode_language_instruction for k in indices]
        contexts = [self.banks[k].context() for k in indices]
        actions = [list(self.envs[k].language_skill_set) for k in indices]
        replan = [row for row, k in enumerate(indices) if not self._plans[k]]
        follow = [row for row, k in enumerate(indices) if self._plans[k]]  # loop="eb", mid-plan: not asked
        responses: list[str] = []
        with torch.no_grad():
            if replan:
                responses, planned = self.backbone.act_and_embed(
                    [observations[r] for r in replan], [instructions[r] for r in replan],
                    [contexts[r] for r in replan], [actions[r] for r in replan],
                )  # fmt: skip
            followed = []
            for row in follow:
                k = indices[row]
                self._actions[k] = self._plans[k].pop(0)
                self._planned[k] = False
                followed.append(self.backbone.embed(observations[row], instructions[row], contexts[row],
                                                    self._actions[k], action_names=actions[row]))  # fmt: skip
        for row, response in zip(replan, responses, strict=True):
            k = indices[row]
            plan = decode_plan(response, actions[row])
            self._responses[k] = response  # the reasoning handed to every env step of this plan
            self._actions[k] = plan[0] if plan else EMPTY_PLAN
            self._plans[k] = plan[1:] if self.loop == "eb" else []
            self._planned[k] = True
        if not follow:
            embeddings = planned.float()  # (n, D)
        else:
            embeddings = torch.empty(len(indices), self.backbone.embedding_dim)  # (n, D)
            if replan:
                embeddings[replan] = planned.float()
            embeddings[follow] = torch.stack(followed).float()
        norms = embeddings.norm(dim=-1, keepdim=True).clamp_min(1e-8)  # (n, 1), one op for all rows
        units = embeddings / norms  # (n, D)
        for row, k in enumerate(indices):
            self._embedding[k] = embeddings[row]
            self._unit[k] = units[row]
            kept = self._kept_units[k]
            self._max_similarity[k] = float((kept @ units[row]).max()) if kept.shape[0] else -1.0
            self._descriptions[k] = observations[row].get("description", "")
            self._rule_keep[k] = float(keep_rule(observations[row], contexts[row], self._actions[k],
                                                 first=bool(self._first_step[k]),
                                                 unseen_effect=getattr(self.envs[k], "unseen_effect", None)))  # fmt: skip
        if self.ask_agent_keep:  # μ_Simple: one more batched agent call, asking whether to keep
            keeps = self.backbone.should_keep_batch(observations, instructions, contexts)
            for k, keep in zip(indices, keeps, strict=True):
                self._agent_keep[k] = float(keep)

    def _output(self) -> TensorDictBase:
        out = {
            "embedding": self._embedding.clone(),
            "max_similarity": _column(self._max_similarity),
            "agent_keep": _column(self._agent_keep),
            "rule_keep": _column(self._rule_keep),
            "first_step": _column(self._first_step),
            "episode_index": _column(self._episode_index, torch.int64),
            "task_success": _column(self._task_success),
            "action_valid": _column(self._action_valid),
        }
        if self.text_observation:
            out["description"] = NonTensorStack(*self._descriptions)
        if self.group_size > 1:
            out["episode_group"] = _column(self._episode_group, torch.int64)
        return TensorDict(out, batch_size=self.batch_size)


def _column(values: list, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    return torch.tensor(values, dtype=dtype).unsqueeze(-1)  # (B, 1)
