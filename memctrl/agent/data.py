"""Behaviour-cloning batches: demonstrations rendered with HFBackbone's own prompt functions and image resize.

A batch row is the acting prompt exactly as ``HFBackbone`` sends it (``prompts.action_messages`` with the same
``style`` and ``describe_observation``, the processor's chat template, ``hf.resize_image``), followed by the
teacher's answer in the compact format and the end-of-turn token. The answer's tokens carry the behaviour-cloning
label (``labels``); ``losses`` adds the prompt's own text tokens as next-token targets (``prompt_labels``).

Demonstrations are drawn in chunks: chunk ``j`` is a fixed function of ``(seed, j)`` (episodes, memory policies,
horizons), so a resumed run regenerates exactly the batches it would have seen.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from memctrl.agent.teacher import (
    MEMORY_POLICIES,
    BatchActor,
    Demonstration,
    demonstrations,
    play_episodes,
    teacher_episode,
)
from memctrl.agent.tokenizer import ASSISTANT, END, IMAGE
from memctrl.backbones import prompts
from memctrl.backbones.compact_prompts import compact_answer
from memctrl.backbones.hf import resize_image
from memctrl.envs.babyai import SUBSETS, BabyAIEBEnv
from memctrl.envs.babyai.env import TRAIN_EPISODES

IGNORE = -100  # label of a token the loss skips


def draw_chunk(
    cfg: Any, envs: dict[str, BabyAIEBEnv], seed: int, chunk: int, actor: BatchActor | None = None
) -> list[list[Demonstration]]:
    """Chunk ``chunk``'s ``cfg.steps_per_chunk`` batches of ``cfg.batch_size`` demonstrations.

    Episodes (subset, train index, memory policy, horizon) are drawn until the chunk is full; its rows are grouped
    by context length so a batch pads little, and the batches are shuffled. With an ``actor`` (the agent being
    trained, on a batch of states), each episode is played by it with chance ``cfg.dagger_share`` and labelled by
    the teacher (DAgger); those episodes wait until ``cfg.dagger_batch`` of them are drawn (or the chunk is full)
    and then play in lockstep, each on its own env and random stream, one batched agent call per step. Each
    demonstration whose goal only the memory shows is drawn ``cfg.memory_goal_repeat`` times (:func:`repeated`).
    """
    rng = np.random.default_rng([seed, chunk])
    policies, repeat = memory_policies(cfg), memory_goal_repeat(cfg)
    need = cfg.steps_per_chunk * cfg.batch_size
    rows: list[Demonstration] = []
    played: list = []  # teacher_episode generators the actor plays, not started yet
    while len(rows) < need:
        subset = SUBSETS[int(rng.integers(len(SUBSETS)))]
        policy = policies[int(rng.integers(len(policies)))]
        horizon = cfg.horizons[int(rng.integers(len(cfg.horizons)))]
        rate = float(rng.choice(cfg.random_rates))
        by_agent = actor is not None and rng.random() < cfg.dagger_share
        index = int(rng.integers(TRAIN_EPISODES))
        if by_agent:
            env = BabyAIEBEnv(subset, split="train", resolution=envs[subset].resolution)
            played.append(teacher_episode(
                env, index, policy=policy, rate=rate, horizon=horizon, action_noise=0.0,
                rng=np.random.default_rng(int(rng.integers(2**63))), played=True,
            ))  # fmt: skip
        else:
            rows += repeated(demonstrations(envs[subset], index, policy=policy, rate=rate, horizon=horizon,
                                            action_noise=cfg.action_noise, rng=rng), repeat)  # fmt: skip
        if played and (len(played) >= cfg.dagger_batch or len(rows) >= need):
            rows += repeated([row for episode in play_episodes(played, actor) for row in episode], repeat)
            played = []
    order = rng.permutation(len(rows))[:need]
    order = sorted(order, key=lambda i: len(rows[i].context))
    batches = [[rows[i] for i in order[k : k + cfg.batch_size]] for k in range(0, need, cfg.batch_size)]
    return [batches[i] for i in rng.permutation(len(batches))]


def memory_policies(cfg: Any) -> list[str]:
    """The memory policies episodes are drawn from, uniformly (``pretrain.memory_policies``; a policy listed twice is
    drawn twice as often), checked against :data:`MEMORY_POLICIES`."""
    policies = list(cfg.get("memory_policies") or MEMORY_POLICIES)
    unknown = sorted(set(policies) - set(MEMORY_POLICIES))
    if unknown:
        raise ValueError(f"pretrain.memory_policies has {unknown}; valid policies are {list(MEMORY_POLICIES)}")
    return policies


def memory_goal_repeat(cfg: Any) -> int:
    """``pretrain.memory_goal_repeat`` (1 where a config predates it), checked: a whole number of at least 1."""
    repeat = cfg.get("memory_goal_repeat", 1)
    if isinstance(repeat, bool) or not isinstance(repeat, int) or repeat < 1:
        raise ValueError(
            f"pretrain.memory_goal_repeat={repeat!r} must be a whole number >= 1 (1: each demonstration once)"
        )
    return repeat


def repeated(rows: list[Demonstration], repeat: int) -> list[Demonstration]:
    """``rows`` with each one whose goal only the memory shows (``Demonstration.from_memory``) ``repeat`` times in
    its place: the steps where the agent must read its goal off the memory weigh ``repeat`` times in the loss."""
    if repeat == 1:
        return rows
    return [row for row in rows for _ in range(repeat if row.from_memory else 1)]


def train_envs(resolution: int) -> dict[str, BabyAIEBEnv]:
    return {subset: BabyAIEBEnv(subset, split="train", resolution=resolution) for subset in SUBSETS}


def chat(demo: Demonstration, cfg: Any) -> prompts.ChatPrompt:
    return prompts.action_messages(
        demo.observation, demo.instruction, demo.context, demo.action_names, style=cfg.prompt,
        describe_observation=cfg.describe_observation,
    )  # fmt: skip


def encode(processor: Any, batch: list[Demonstration], cfg: Any) -> dict[str, torch.Tensor]:
    """``input_ids``, ``attention_mask``, ``pixel_values`` and ``labels`` (the answer's tokens) of a batch, right-padded."""
    texts, images = [], []
    for demo in batch:
        messages, arrays = chat(demo, cfg)
        prompt = processor.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
        texts.append(f"{prompt}{answer_text(demo, cfg)} {END}")
        images.append([resize_image(array, cfg.image_size) for array in arrays])
    side, processor.tokenizer.padding_side = processor.tokenizer.padding_side, "right"
    try:
        inputs = processor(
            text=texts, images=images, padding=True, add_special_tokens=False, return_tensors="pt"
        )
    finally:
        processor.tokenizer.padding_side = side
    ids = inputs["input_ids"]  # (B, L)
    positions = torch.arange(ids.shape[1])
    # The answer starts after the last assistant marker; padding carries no label.
    assistant = processor.tokenizer.convert_tokens_to_ids(ASSISTANT)
    start = ids.shape[1] - 1 - (ids == assistant).flip(1).int().argmax(dim=1)  # (B,)
    answer = (positions[None] > start[:, None]) & inputs["attention_mask"].bool()
    inputs["labels"] = torch.where(answer, ids, torch.full_like(ids, IGNORE))
    return dict(inputs)


def answer_text(demo: Demonstration, cfg: Any) -> str:
    """The teacher's answer the agent learns to give: the action, after the goal with ``pretrain.reasoning``, and
    after the step its object was last seen at with ``pretrain.sighting`` as well (``compact_answer``)."""
    if not getattr(cfg, "reasoning", False):
        return compact_answer(demo.action)
    return compact_answer(demo.action, demo.goal, demo.seen if getattr(cfg, "sighting", False) else None)


def prompt_labels(processor: Any, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    """The prompt's own text tokens as next-token targets (``pretrain.prompt_loss_weight``): every real token
    before the answer except the image placeholders, whose slots hold image features and not a word."""
    image = processor.tokenizer.convert_tokens_to_ids(IMAGE)
    ids = batch["input_ids"]
    text = batch["attention_mask"].bool() & (batch["labels"] == IGNORE) & (ids != image)
    return torch.where(text, ids, torch.full_like(ids, IGNORE))


def losses(
    model: Any, processor: Any, batch: dict[str, torch.Tensor], prompt_weight: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(training loss, answer loss)`` of a batch: the teacher's answer's mean token cross-entropy (behaviour
    cloning), plus ``prompt_weight`` times the prompt's own next-token loss (0: behaviour cloning alone).

    The forward leaves the padding mask out: the rows are right-padded, so under the causal mask no real token
    attends to a pad and the positions are the same. The losses, which read real tokens only, are unchanged
    (tested), and SDPA runs its causal kernel, which skips the masked half (a step 1.1-1.2x faster on the default
    agent: benchmarks/agent_train_step.py).
    """
    inputs = {key: batch[key] for key in ("input_ids", "pixel_values")}
    logits = model(**inputs).logits[:, :-1].float()  # (B, L - 1, V): position t predicts token t + 1

    def next_token_loss(labels: torch.Tensor) -> torch.Tensor:
        return torch.nn.functional.cross_entropy(
            logits.reshape(-1, logits.shape[-1]), labels[:, 1:].reshape(-1), ignore_index=IGNORE
        )

    answer = next_token_loss(batch["labels"])
    if not prompt_weight:
        return answer, answer
    return answer + prompt_weight * next_token_loss(prompt_labels(processor, batch)), answer


def corpus(cfg: Any, seed: int) -> list[str]:
    """Texts the vocabulary is collected from: train-split prompts in both styles and the answers' format."""
    rng = np.random.default_rng([seed, 10**6])
    envs = {subset: BabyAIEBEnv(subset, split="train", render=False) for subset in SUBSETS}
    texts = [compact_answer("turn left")]
    for env in envs.values():
        for _ in range(cfg.vocab_episodes):
            demos = demonstrations(
                env, int(rng.integers(TRAIN_EPISODES)), policy="complete", rate=1.0, horizon=2, action_noise=0.2,
                rng=rng,
            )  # fmt: skip
            if getattr(cfg, "reasoning", False):  # the answers' goals: words of the instructions, "goal" and "explore"
                texts += [answer_text(demo, cfg) for demo in demos]
            for demo in demos[:: max(1, len(demos) // 3)]:
                demo.observation = {**demo.observation, "head_rgb": None}
                for style in prompts.PROMPT_STYLES:
                    messages, _ = prompts.action_messages(
                        demo.observation, demo.instruction, demo.context, demo.action_names, style=style
                    )
                    texts += [item["text"] for item in messages[0]["content"] if item["type"] == "text"]
    return texts
