"""The CPU planner backbone: the protocol, a frozen deterministic encoder, and a response the decoder reads."""

from __future__ import annotations

import json

import pytest
import torch

from memctrl.backbones import decode_plan
from memctrl.backbones.base import Backbone
from memctrl.backbones.encoder import N_FEATURES, ObservationEncoder
from memctrl.backbones.planner import PlannerBackbone
from memctrl.envs import BabyAIEBEnv


@pytest.fixture
def env():
    env = BabyAIEBEnv(eval_set="spatial", render=False)
    env.reset(episode_index=3)
    return env


def test_planner_backbone_is_a_backbone():
    assert isinstance(PlannerBackbone(), Backbone)


def test_encoder_is_deterministic_dense_and_lossless(env):
    a = ObservationEncoder(320, seed=0)
    b = ObservationEncoder(320, seed=0)
    obs, instruction = env.last_observation, env.episode_language_instruction
    e = a(obs, instruction)
    assert e.shape == (320,) and e.dtype == torch.float32
    torch.testing.assert_close(e, b(obs, instruction))
    assert (e != 0).float().mean() > 0.9  # dense, like a model's hidden state
    # The rotation is orthogonal: the features come back exactly.
    features = torch.zeros(320)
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
    torch.testing.assert_close(embeddings, torch.stack([backbone.embed(obs, instruction)] * 2))


def test_reseed_replays_the_same_imperfections(env):
    backbone = PlannerBackbone(p_random_action=0.5)
    obs, instruction, skills = env.last_observation, env.episode_language_instruction, env.language_skill_set
    backbone.reseed(7)
    first = [backbone.act(obs, instruction, [], skills) for _ in range(20)]
    backbone.reseed(7)
    assert [backbone.act(obs, instruction, [], skills) for _ in range(20)] == first
