"""The extension-point examples in ``examples/``: each ``main()`` runs, and does what its docstring claims."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
import torch

from memctrl.backbones.base import Backbone
from memctrl.backbones.decoding import decode_plan
from memctrl.envs.babyai import BabyAIEBEnv

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def load_example(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(f"examples_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def gate_run():
    return load_example("custom_gate").main(stride=3)


@pytest.fixture(scope="module")
def agent_example():
    module = load_example("custom_agent")
    return module, module.main()


def test_custom_gate_keeps_exactly_the_first_and_every_third_step(gate_run):
    records = gate_run["stride_3"]["records"]
    assert len(records) == 5 * 4  # the toy config: 4 eval episodes of each of the 5 subsets
    for record in records:  # steps 0, 3, 6, ... of each episode
        assert record.kept == math.ceil(record.steps / 3), record
    assert all(r.kept == 0 for r in gate_run["none"]["records"])
    assert all(r.kept == r.steps for r in gate_run["complete"]["records"])
    assert 0.3 < gate_run["stride_3"]["kept_fraction"] < 0.45


def test_custom_gate_counts_steps_per_sub_episode():
    from tensordict import TensorDict

    gate = load_example("custom_gate").StrideGate(2)
    firsts = [
        [1, 1],
        [0, 0],
        [0, 1],
        [0, 0],
        [1, 0],
    ]  # sub-episode 1 restarts at t = 2, sub-episode 0 at t = 4
    kept = [gate(TensorDict(first_step=torch.tensor(f, dtype=torch.float32)[:, None], batch_size=[2]))["action"]
            for f in firsts]  # fmt: skip
    assert torch.cat(kept, dim=1).tolist() == [[1, 0, 1, 0, 1], [1, 0, 1, 0, 1]]
    gate = load_example("custom_gate").StrideGate(3)
    kept = [gate(TensorDict(first_step=torch.tensor(f, dtype=torch.float32)[:, None], batch_size=[2]))["action"]
            for f in firsts]  # fmt: skip
    assert torch.cat(kept, dim=1).tolist() == [[1, 0, 0, 1, 1], [1, 0, 1, 0, 0]]


def test_custom_env_complete_memory_beats_no_memory():
    success = load_example("custom_env").main()
    assert success["complete"] == 1.0  # the cue is always in context, and the agent always uses it
    assert success["complete"] - success["none"] >= 0.4  # without it the agent guesses one door of three


def test_custom_env_honours_the_contract():
    module = load_example("custom_env")
    env = module.ColourCorridorEnv()
    obs = env.reset(episode_index=3)
    assert obs["head_rgb"].dtype == np.uint8
    assert obs["head_rgb"].shape == (32, 32, 3) and isinstance(obs["description"], str)
    for _ in range(env.length):
        obs, reward, done, info = env.step("move forward")
        assert info["last_action_success"] == 1.0 and not done
    obs, reward, done, info = env.step(f"go through the {env.cue} door")
    assert done and reward == 1.0 and info["task_success"] == 1.0
    assert {"task_progress", "env_feedback"} <= set(info)
    assert isinstance(module.CueAgent(), Backbone)


def test_custom_agent_answers_valid_action_names(agent_example):
    _, out = agent_example
    episode = out["episode"]
    assert episode["actions"] and set(episode["actions"]) <= set(episode["action_names"])
    assert set(out["gates"]) == {"none", "complete"}
    assert out["gates"]["complete"]["kept_fraction"] == 1.0 and out["gates"]["none"]["kept_fraction"] == 0.0


def test_custom_agent_embedding_is_deterministic_and_sized(agent_example):
    module, _ = agent_example
    env = BabyAIEBEnv("base", render=False)
    obs = env.reset(0)
    first, second = module.KeywordAgent(), module.KeywordAgent()
    assert isinstance(first, Backbone)
    embedding = first.embed(obs, env.episode_language_instruction, action="turn left")
    assert embedding.shape == (first.embedding_dim,)
    assert torch.equal(embedding, second.embed(obs, env.episode_language_instruction, action="turn left"))
    assert torch.isclose(embedding.norm(), torch.tensor(1.0))
    responses, batch = first.act_and_embed(
        [obs], [env.episode_language_instruction], [[]], [env.language_skill_set]
    )
    action = decode_plan(responses[0], env.language_skill_set)[0]
    assert torch.equal(batch[0], first.embed(obs, env.episode_language_instruction, action=action))


def test_custom_agent_training_moved_every_head_parameter(agent_example):
    _, out = agent_example
    training = out["training"]
    assert len(training["iterations"]) == 2  # the toy config's online.iterations
    assert training["parameter_change"] and min(training["parameter_change"].values()) > 0
