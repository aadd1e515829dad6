"""The CPU planner backbone: the protocol, a frozen deterministic encoder, and a response the decoder reads."""

from __future__ import annotations

import json

import pytest
import torch

from memctrl.backbones import decode_plan
from memctrl.backbones.base import Backbone
from memctrl.envs.babyai import BabyAIEBEnv
from memctrl.envs.babyai.encoder import N_FEATURES, ObservationEncoder
from memctrl.envs.babyai.planner import PlannerBackbone


@pytest.fixture
def env():
    env = BabyAIEBEnv(eval_set="spatial", render=False)
    env.reset(episode_index=3)
    return env


def test_planner_backbone_is_a_backbone():
    assert isinstance(PlannerBackbone(), Backbone)


def test_encoder_is_deterministic_dense_and_lossless(env):
    a = ObservationEncoder(336, seed=0)
    b = ObservationEncoder(336, seed=0)
    obs, instruction = env.last_observation, env.episode_language_instruction
    e = a(obs, instruction)
    assert e.shape == (336,) and e.dtype == torch.float32
    torch.testing.assert_close(e, b(obs, instruction))
    assert (e != 0).float().mean() > 0.9  # dense, like a model's hidden state
    # The rotation is orthogonal: the features come back exactly.
    features = torch.zeros(336)
    features[:N_FEATURES] = torch.from_numpy(a.features(obs, instruction))
    torch.testing.assert_close(torch.from_numpy(a._rotation).T @ e, features, atol=1e-5, rtol=0)


def test_encoder_separates_what_is_seen_and_what_is_asked(env):
    enc = ObservationEncoder()
    obs = env.last_observation
    assert not torch.allclose(enc(obs, "pick up the red ball"), enc(obs, "pick up the blue key"))
    empty = {**obs, "objects": [], "description": ""}
    assert not torch.allclose(enc(obs, "x"), enc(empty, "x"))


def test_too_small_embedding_dim_is_rejected():
    with pytest.raises(ValueError, match=f"embedding_dim must be >= {N_FEATURES}"):
        ObservationEncoder(64)


def test_act_returns_embodiedbench_json_with_a_valid_action_name(env):
    backbone = PlannerBackbone(p_random_action=0.0, p_hallucinate=0.0)
    text = backbone.act(env.last_observation, env.episode_language_instruction, [], env.language_skill_set)
    response = json.loads(text)
    assert {
        "visual_state_description",
        "reasoning_and_reflection",
        "language_plan",
        "executable_plan",
    } <= set(response)
    assert decode_plan(text, env.language_skill_set) == [response["executable_plan"][0]["action_name"]]


def test_act_and_embed_matches_one_at_a_time(env):
    backbone = PlannerBackbone(p_random_action=0.0, p_hallucinate=0.0)
    obs, instruction, skills = env.last_observation, env.episode_language_instruction, env.language_skill_set
    responses, embeddings = backbone.act_and_embed([obs, obs], [instruction] * 2, [[], []], [skills, skills])
    assert responses == [backbone.act(obs, instruction, [], skills)] * 2
    (action,) = decode_plan(responses[0], skills)  # each observation is embedded with the action it proposes
    torch.testing.assert_close(embeddings, torch.stack([backbone.embed(obs, instruction, (), action)] * 2))


def test_reseed_replays_the_same_imperfections(env):
    backbone = PlannerBackbone(p_random_action=0.5)
    obs, instruction, skills = env.last_observation, env.episode_language_instruction, env.language_skill_set
    backbone.reseed(7)
    first = [backbone.act(obs, instruction, [], skills) for _ in range(20)]
    backbone.reseed(7)
    assert [backbone.act(obs, instruction, [], skills) for _ in range(20)] == first


def test_encoder_reads_the_context_like_a_prompt_final_hidden_state(env):
    from memctrl.envs.babyai.encoder import N_ACTION_FEATURES, N_CONTEXT_FEATURES
    from memctrl.memory import MemoryEntry

    enc = ObservationEncoder()
    obs, instruction = env.last_observation, env.episode_language_instruction
    names = [o["name"] for o in obs["objects"]]
    assert names, "the fixture's first observation shows objects"
    kept = MemoryEntry(observation=obs, action="turn left", feedback="", step=obs["env_step"])
    alone, remembered = enc.features(obs, instruction), enc.features(obs, instruction, [kept])
    end = N_FEATURES - N_ACTION_FEATURES
    block = slice(end - N_CONTEXT_FEATURES, end)
    # Empty context: nothing remembered, everything in view is new to memory.
    assert alone[block][:24].sum() == 0 and alone[block][24:48].sum() == len(set(names) & _pairs(names))
    # The same view in context: all of it remembered, none of it new; fullness and the kept start view show.
    assert remembered[block][24:48].sum() == 0 and remembered[block][:24].sum() == alone[block][24:48].sum()
    assert remembered[block][48] == pytest.approx(1 / 8) and remembered[block][49] == float(
        obs["env_step"] == 0
    )
    # Everything before the context block is the (O_c, I) part, unchanged by the context.
    assert (alone[: block.start] == remembered[: block.start]).all()
    backbone = PlannerBackbone()
    assert backbone.embeds_context
    responses, embeddings = backbone.act_and_embed([obs], [instruction], [[kept]], [env.language_skill_set])
    (action,) = decode_plan(responses[0], env.language_skill_set)
    torch.testing.assert_close(embeddings[0], backbone.embed(obs, instruction, [kept], action))


def test_encoder_reads_the_proposed_action(env):
    from memctrl.envs.babyai.encoder import N_ACTION_FEATURES
    from memctrl.envs.babyai.skills import SKILL_KINDS, parse_skill
    from memctrl.memory import MemoryEntry

    enc = ObservationEncoder()
    obs, instruction = env.last_observation, env.episode_language_instruction
    seen = obs["objects"][0]["name"]
    assert parse_skill(f"go through the {seen}") == ("go through", seen)
    assert parse_skill("turn left") == ("turn left", None) and parse_skill("fly away") == (None, None)
    block = slice(N_FEATURES - N_ACTION_FEATURES, N_FEATURES)
    turn = enc.features(obs, instruction, (), "turn right")[block]
    assert turn[SKILL_KINDS.index("turn right")] == 1 and turn.sum() == 1  # no object: no target flags
    none = enc.features(obs, instruction, (), None)[block]
    assert (
        none[len(SKILL_KINDS)] == 1 and none.sum() == 1
    )  # no action (or an unreadable one) has its own slot
    # The target flags: named by the instruction, in view, shown by the context.
    kept = MemoryEntry(observation=obs, action="turn left", feedback="", step=obs["env_step"])
    pick = enc.features(obs, instruction, [kept], f"navigate to the {seen}")[block]
    assert pick[SKILL_KINDS.index("navigate to")] == 1
    assert list(pick[-3:]) == [float(seen in instruction), 1.0, 1.0]
    # Only the action block moves with the action.
    other = enc.features(obs, instruction, [kept], "turn left")
    assert (
        other[: block.start]
        == enc.features(obs, instruction, [kept], f"navigate to the {seen}")[: block.start]
    ).all()
    # embed_action=False: the action is not read, as at the end of the prompt.
    blind = PlannerBackbone(embed_action=False)
    assert not blind.embeds_action
    torch.testing.assert_close(blind.embed(obs, instruction, (), "turn left"), blind.embed(obs, instruction))
    assert not torch.equal(
        PlannerBackbone().embed(obs, instruction, (), "turn left"), blind.embed(obs, instruction)
    )


def _pairs(names):
    from memctrl.envs.babyai.encoder import COLORS, TYPES

    return {n for n in names if n.split()[0] in COLORS and n.split()[1] in TYPES}
