"""Expert collection for the offline memory head: the expert acts, the *student* backbone embeds.

As in the paper, the expert (here BabyAI-EB's privileged oracle, in the paper GPT-4o) is rolled out, every
observation it saw is embedded by the student backbone (the frozen MLLM μ will sit on), and each step is
labelled by the rules in ``memctrl.labels`` (the paper's, and our hindsight rule), stored side by side.

The student's embedding of step t is taken with the expert's action (the entry μ decides on; a backbone whose
``embeds_action`` is false ignores it) and the context the rule's labels would have given it (a memory bank fed
by those labels, cut to ``horizon``), so μ learns from the inputs it will see when it gates: one
``embedding_paper`` and one ``embedding_hindsight`` column (one computation, shared, for a backbone whose
embedding ignores the context).

An expert that never fails gives almost no negatives under the paper's rule (GPT-4o succeeds ~57% of the time),
so ``memctrl.experts.base.FallibleExpert`` replaces the expert's action by a uniformly random skill with
probability ``p_random``.

The buffer is a ``TensorDictReplayBuffer`` on ``LazyMemmapStorage`` holding tensors only (torchrl 0.14's
memmap storage corrupts per-row strings), with the text in a ``texts.jsonl`` side file, and torchrl's
``PrioritizedSampler`` with priorities 1 / class frequency: class-balanced sampling.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, PrioritizedSampler, TensorDictReplayBuffer

from memctrl.checkpoint import CheckpointError
from memctrl.errors import ConfigError
from memctrl.labels import LABEL_RULES, check_rule, hindsight_labels, paper_labels
from memctrl.memory import MemoryBank, memory_entry, update_memory


class ExpertBuffer:
    """Expert-labelled embeddings on disk, sampled class-balanced.

    Args:
        directory: where the buffer lives (``buffer/`` memmap storage, ``texts.jsonl``).

    Keyword Args:
        capacity: the most samples held.
        batch_size: samples per ``sample()``.
        label_key: ``"label_<rule>"`` (``paper``, ``hindsight``, ``counterfactual``): the label that is balanced and
            exposed as ``label`` (and that rule's embedding column as ``embedding``, its weight column, if any, as
            ``weight``). Counterfactual samples (``collectors.counterfactual``) live in a buffer of their own
            with the columns ``embedding_counterfactual``, ``label_counterfactual`` and ``weight_counterfactual``.
        seed: seeds the sampler (its own generator, so sampling is reproducible).
        in_memory: sample from a RAM copy (``LazyTensorStorage``) instead of the memmap. On an idle machine
            both sample at about the same rate (``benchmarks/offline_throughput.py``: RAM over memmap
            1.04-1.17); with the cores contended, the memmap's page faults slowed offline training several-fold,
            so the training stage reads the RAM copy. The memmap stays the persisted form; ``save`` writes it
            either way.
    """

    def __init__(
        self,
        directory: str | Path,
        *,
        capacity: int = 200_000,
        batch_size: int = 256,
        label_key: str = "label_paper",
        seed: int = 0,
        in_memory: bool = False,
    ) -> None:
        self.directory = Path(directory)
        self.capacity = capacity
        self.batch_size = batch_size
        self.label_key = label_key
        self.storage = LazyTensorStorage(capacity) if in_memory else LazyMemmapStorage(capacity)
        self.generator = torch.Generator().manual_seed(seed)  # the sampler's; checkpointed with the head
        self.buffer = TensorDictReplayBuffer(
            storage=self.storage,
            sampler=PrioritizedSampler(capacity, alpha=1.0, beta=1.0),
            batch_size=batch_size,
            generator=self.generator,
        )

    def __len__(self) -> int:
        return len(self.buffer)

    def extend(self, data: TensorDict, texts: Iterable[dict[str, Any]] = ()) -> None:
        """Add ``data``'s rows, and their text rows (if any) to ``texts.jsonl``."""
        self.buffer.extend(data)
        self.directory.mkdir(parents=True, exist_ok=True)
        rows = [json.dumps(row) + "\n" for row in texts]
        if rows:
            with open(self.directory / "texts.jsonl", "a") as f:
                f.writelines(rows)

    def labels(self) -> torch.Tensor:
        return self.storage[: len(self)][self.label_key].reshape(-1)

    def prioritize(self, priorities: torch.Tensor) -> None:
        """Draw each sample with probability proportional to ``priorities`` (``(N,)``, one per sample held)."""
        self.buffer.update_priority(torch.arange(len(self)), priorities)

    def balance(self) -> dict[str, float]:
        """Set each sample's priority to 1 / (its class's frequency): balanced draws. Returns the class counts."""
        labels = self.labels()
        positives = float(labels.sum())
        negatives = float(len(labels)) - positives
        if positives == 0 or negatives == 0:
            raise ConfigError(
                f"expert buffer has {positives:.0f} positive and {negatives:.0f} negative {self.label_key} samples; "
                "both classes are needed: raise expert.p_random (more failures) or collect more episodes"
            )
        self.prioritize(torch.where(labels > 0.5, 1.0 / positives, 1.0 / negatives))
        return {"positives": positives, "negatives": negatives}

    def sample(self) -> TensorDict:
        """A batch drawn by the priorities (class-balanced after ``balance``), with the rule's label as ``label``,
        its embedding as ``embedding`` and, where the rule stores one (``weight_<rule>``), its sample weight as
        ``weight``."""
        batch = self.buffer.sample()
        batch["label"] = batch[self.label_key]
        batch["embedding"] = batch[self.label_key.replace("label_", "embedding_", 1)]
        weight_key = self.label_key.replace("label_", "weight_", 1)
        if weight_key in batch.keys():
            batch["weight"] = batch[weight_key]
        return batch

    def save(self) -> None:
        storage = self.storage
        if not isinstance(storage, LazyMemmapStorage):
            storage = LazyMemmapStorage(self.capacity)
            storage.set(torch.arange(len(self)), self.storage[: len(self)])
        storage.dumps(self.directory / "buffer")

    @classmethod
    def load(cls, directory: str | Path, *, in_memory: bool = False, **kwargs: Any) -> ExpertBuffer:
        """The buffer ``save`` wrote under ``directory`` (read into RAM when ``in_memory``)."""
        directory = Path(directory)
        if not (directory / "buffer" / "storage_metadata.json").is_file():
            raise CheckpointError(
                f"no expert buffer under {directory}: expected {directory / 'buffer'} written by ExpertBuffer.save; "
                "run the 'expert' stage first (stage=expert), or rebuild it with restart_stage=expert"
            )
        try:
            # The files' own row count (the capacity they were written with) and the rows in use.
            meta = json.loads((directory / "buffer" / "meta.json").read_text())
            capacity = next(v["shape"][0] for v in meta.values() if isinstance(v, dict) and "shape" in v)
            rows = json.loads((directory / "buffer" / "storage_metadata.json").read_text())["len"]
            kwargs.pop("capacity", None)
            on_disk = cls(directory, capacity=capacity, **kwargs)
            on_disk.storage.loads(directory / "buffer")
        except Exception as err:  # json, numpy's memmap and tensordict each raise their own types
            raise CheckpointError(
                f"expert buffer {directory / 'buffer'} is corrupt or unreadable ({type(err).__name__}: {err}). "
                f"Nothing was changed. Rebuild it with restart_stage=expert"
            ) from err
        if not in_memory:
            return on_disk
        buffer = cls(directory, in_memory=True, capacity=max(1, rows), **kwargs)
        buffer.buffer.extend(on_disk.storage[: len(on_disk)])
        return buffer


def collect_expert_episodes(
    env: Any,
    expert: Any,
    backbone: Any,
    *,
    num_episodes: int,
    episodes: Literal["sequential", "random"] = "random",
    seed: int = 0,
    episode_offset: int = 0,
    subset_id: int = 0,
    horizon: int | None = None,
    label_rules: Sequence[str] = LABEL_RULES,
    on_episode: Callable[[], None] | None = None,
) -> tuple[TensorDict, list[dict[str, Any]], dict[str, float]]:
    """Roll out ``expert`` for ``num_episodes`` on ``env`` and label every step.

    ``horizon`` is the memory horizon of the contexts the student's embeddings are taken with (see the module
    docstring). ``label_rules`` are the rules labelled (``memctrl.labels``); each must be one ``env`` supports.

    Returns:
        a flat TensorDict (``embedding_paper`` / ``embedding_hindsight`` (N, D), ``label_paper`` /
        ``label_hindsight`` / ``valid`` (N, 1), ``episode_id`` / ``step`` / ``subset_id`` (N, 1)), the matching
        text rows, and summary statistics.
    """
    for rule in label_rules:
        check_rule(rule, env)
    rng = np.random.default_rng(seed)
    rows: list[dict[str, Any]] = []
    embeddings: dict[str, list[torch.Tensor]] = {rule: [] for rule in label_rules}
    successes = 0
    for e in range(num_episodes):
        index = (
            e % env.number_of_episodes
            if episodes == "sequential"
            else int(rng.integers(env.number_of_episodes))
        )
        observation = env.reset(episode_index=index)
        expert.reset(env)
        instruction = env.episode_language_instruction
        steps, done, info = [], False, {"task_success": 0.0}
        progress = 0.0
        observations: list[dict[str, Any]] = []
        infos: list[dict[str, Any]] = []
        while not done:
            action = expert.act(env)
            observations.append(observation)
            # The raw response lets an EmbodiedBench env end the episode on an empty plan, as EB does.
            next_observation, _, done, info = env.step(action, reasoning=expert.last_response)
            infos.append(info)
            expert.update(info)
            steps.append(
                {
                    "visible": {obj["name"] for obj in observation.get("objects", ())},
                    "action": action,
                    "valid": bool(info["last_action_success"]),
                    "progress": float(info["task_progress"]) > progress,
                    "feedback": info["env_feedback"],
                    "description": observation.get("description", ""),
                }
            )
            observation = next_observation
            progress = max(progress, float(info["task_progress"]))
        success = bool(info["task_success"])
        successes += success
        labels = {"paper": paper_labels(steps, success)}
        if "hindsight" in label_rules:
            labels["hindsight"] = hindsight_labels(steps, instruction, action_target=env.action_target,
                                                   unseen_effect=getattr(env, "unseen_effect", None),
                                                   horizon=horizon)  # fmt: skip
        for rule in label_rules:
            if rule != label_rules[0] and not backbone.embeds_context:
                embeddings[rule] += embeddings[label_rules[0]][-len(steps) :]  # the same inputs
                continue
            embeddings[rule] += _embed_with_context(backbone, observations, steps, infos, instruction, labels[rule],
                                                    horizon, list(env.language_skill_set))  # fmt: skip
        for t, step in enumerate(steps):
            rows.append(
                {
                    "episode_id": episode_offset + e,
                    "episode_index": index,
                    "step": t,
                    "subset_id": subset_id,
                    "instruction": instruction,
                    "description": step["description"],
                    "action": step["action"],
                    "feedback": step["feedback"],
                    "valid": step["valid"],
                    "episode_success": success,
                    **{f"label_{rule}": labels[rule][t] for rule in label_rules},
                }
            )
        if on_episode is not None:
            on_episode()
    n = len(rows)

    def column(key: str, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        return torch.tensor([[float(row[key])] for row in rows], dtype=dtype)  # (N, 1)

    data = TensorDict(
        {
            **{
                f"embedding_{rule}": torch.stack(embeddings[rule])
                if rows
                else torch.zeros(0, backbone.embedding_dim)
                for rule in label_rules
            },  # fmt: skip
            **{f"label_{rule}": column(f"label_{rule}") for rule in label_rules},
            "valid": column("valid"),
            "episode_id": column("episode_id", torch.int64),
            "step": column("step", torch.int64),
            "subset_id": column("subset_id", torch.int64),
        },
        batch_size=[n],
    )
    stats = {
        "episodes": float(num_episodes),
        "success": successes / max(1, num_episodes),
        "samples": float(n),
    }
    return data, rows, stats


def _embed_with_context(
    backbone: Any,
    observations: list[dict[str, Any]],
    steps: list[dict[str, Any]],
    infos: list[dict[str, Any]],
    instruction: str,
    labels: list[float],
    horizon: int | None,
    action_names: list[str],
) -> list[torch.Tensor]:
    """The student's ``(D,)`` embedding of each step, given the context a memory fed by ``labels`` holds then.

    The episode is replayed from its record (``infos``: the env's answers), so each step's entry is built and
    kept as ``memctrl.memory.play_memory_step`` would, without the env."""
    bank, out = MemoryBank(horizon), []
    for observation, step, info, label in zip(observations, steps, infos, labels, strict=True):
        with torch.no_grad():
            out.append(backbone.embed(observation, instruction, bank.context(), step["action"],
                                      action_names=action_names).float())  # fmt: skip
        update_memory(bank, memory_entry(observation, step["action"], info), label > 0.5)
    return out
