from __future__ import annotations

import json

import pytest
import torch

from collectors.expert import ExpertBuffer, collect_expert_episodes
from memctrl.checkpoint import CheckpointError
from memctrl.envs.babyai import BabyAIEBEnv
from memctrl.experts.base import FallibleExpert
from memctrl.labels import check_rule, hindsight_labels, paper_labels
from tests.fakes import CountingEnv, EchoBackbone


def _step(visible, action, valid, progress=False):
    return {"visible": set(visible), "action": action, "valid": valid, "progress": progress}


def test_paper_labels_positive_when_valid_or_episode_succeeded():
    steps = [_step([], "turn left", True), _step([], "pick up the red ball", False)]
    assert paper_labels(steps, success=False) == [1.0, 0.0]
    assert paper_labels(steps, success=True) == [1.0, 1.0]


def test_hindsight_labels_mark_first_sightings_of_what_is_needed_and_progress():
    steps = [
        _step(["red ball", "grey door"], "turn left", True),  # first sighting of the ball, needed at t=2
        _step(["red ball", "blue key"], "turn left", True),  # ball already seen; the key is never needed
        _step(["purple box"], "navigate to the red ball", True),  # the instruction names the purple box
        _step(["red ball"], "pick up the red ball", True, progress=True),  # finished a subgoal
        _step([], "turn right", True),
    ]
    hindsight = hindsight_labels(
        steps, "if you see a purple box, pick up the red ball", action_target=BabyAIEBEnv.action_target
    )
    assert hindsight == [1.0, 0.0, 1.0, 1.0, 0.0]


def test_hindsight_labels_see_only_the_context_the_labels_built_and_keep_unseen_changes():
    steps = [
        _step(["red ball"], "turn left", True),  # kept: the instruction names the ball
        _step(
            ["grey door"], "go through the grey door", True
        ),  # kept: passing a door leaves no trace in view
        _step(["blue key"], "put down the object in hand", False),  # an invalid put-down changed nothing
        _step(["red ball"], "turn left", True),  # the ball's entry is still within the horizon of 2
        _step(["blue key"], "put down the object in hand", True),  # kept: the ball's entry leaves the horizon
        _step(["red ball"], "navigate to the red ball", True),  # so the ball is new to memory again
    ]
    env = {"action_target": BabyAIEBEnv.action_target, "unseen_effect": BabyAIEBEnv.unseen_effect}
    hindsight = hindsight_labels(steps, "go to the red ball", **env, horizon=2)
    assert hindsight == [1.0, 1.0, 0.0, 0.0, 1.0, 1.0]
    unlimited = hindsight_labels(steps, "go to the red ball", **env)
    assert unlimited == [1.0, 1.0, 0.0, 0.0, 1.0, 0.0]
    # An env that names no unseen-effect actions (EmbodiedBench's adapters): passing the door is not kept for it.
    generic = hindsight_labels(steps, "go to the red ball", action_target=BabyAIEBEnv.action_target, horizon=2)
    assert generic[1] == 0.0


def test_the_hindsight_rule_is_refused_for_an_env_that_cannot_name_targets():
    class NoTargets:  # as EmbodiedBench's adapters: no action_target, no objects in view
        pass

    check_rule("paper", NoTargets())
    with pytest.raises(ValueError, match="hindsight label rule needs the env.*NoTargets does not"):
        check_rule("hindsight", NoTargets())
    with pytest.raises(ValueError, match="unknown label rule 'oracle'"):
        check_rule("oracle", NoTargets())


def test_planner_embeddings_are_taken_with_the_context_each_rule_builds():
    from memctrl.envs.babyai.oracle import OracleExpert
    from memctrl.envs.babyai.planner import PlannerBackbone

    env = BabyAIEBEnv("base", render=False)
    backbone = PlannerBackbone()
    data, rows, _ = collect_expert_episodes(
        env, FallibleExpert(OracleExpert(), p_random=0.5, seed=1), backbone, num_episodes=4, seed=1, horizon=3
    )
    differ = data["label_paper"] != data["label_hindsight"]
    assert differ.any(), "the two rules disagree somewhere, so their contexts differ"
    assert not torch.allclose(data["embedding_paper"], data["embedding_hindsight"])
    # Step 0 of every episode has an empty context under both rules: the same embedding.
    first = data["step"].squeeze(-1) == 0
    torch.testing.assert_close(data["embedding_paper"][first], data["embedding_hindsight"][first])
    # ... and each step is embedded with the expert's action, the one its memory entry would hold.
    env.reset(episode_index=rows[0]["episode_index"])
    observation, instruction = env.last_observation, env.episode_language_instruction
    torch.testing.assert_close(
        data["embedding_paper"][0], backbone.embed(observation, instruction, (), rows[0]["action"])
    )
    assert not torch.equal(data["embedding_paper"][0], backbone.embed(observation, instruction, (), None))


def test_fallible_expert_replaces_actions_at_the_configured_rate():
    class Always:
        last_response = ""

        def reset(self, env): ...
        def act(self, env):
            return "turn left"  # noqa: E704

        def update(self, info): ...

    expert = FallibleExpert(Always(), p_random=0.5, seed=0)
    env = CountingEnv()
    actions = [expert.act(env) for _ in range(4000)]
    replaced = sum(a != "turn left" for a in actions) / len(actions)
    assert abs(replaced - 0.5 * 3 / 4) < 0.03  # a random skill is "turn left" a quarter of the time
    with pytest.raises(ValueError, match=r"p_random must lie in \[0, 1\]"):
        FallibleExpert(Always(), p_random=1.5)


def _collect(tmp_path, label_key="label_paper", failing=True):
    class Oracle:
        last_response = ""

        def reset(self, env): ...
        def act(self, env):  # odd episodes end on an invalid action, so they fail
            last = env.t == 2 + env.current_episode_index % 3
            return "fly" if failing and last and env.current_episode_index % 2 else "turn left"

        def update(self, info): ...

    env = CountingEnv()
    data, rows, stats = collect_expert_episodes(
        env, Oracle(), EchoBackbone(), num_episodes=5, episodes="sequential"
    )
    buffer = ExpertBuffer(tmp_path / "expert", batch_size=400, label_key=label_key)
    buffer.extend(data, rows)
    return buffer, data, stats


def test_collection_embeds_with_the_student_and_labels_every_step(tmp_path):
    buffer, data, stats = _collect(tmp_path)
    assert len(buffer) == 3 + 4 + 5 + 3 + 4
    assert stats["success"] == pytest.approx(3 / 5)
    assert data["embedding_paper"].shape == data["embedding_hindsight"].shape == (19, 8)
    # EchoBackbone's embedding ignores the context, so both rules share one computation.
    torch.testing.assert_close(data["embedding_paper"], data["embedding_hindsight"])
    # Episodes 1 and 3 failed on an invalid last step: those steps are the paper rule's only negatives.
    negatives = data["label_paper"].squeeze(-1) == 0
    assert data["episode_id"][negatives].unique().tolist() == [1, 3]
    rows = [json.loads(line) for line in (tmp_path / "expert" / "texts.jsonl").read_text().splitlines()]
    assert len(rows) == 19 and rows[0]["action"] == "turn left"


def rows_of(data):
    return [{"step": int(step)} for step in data["step"].reshape(-1)]


def test_buffer_balances_classes_and_survives_a_reload(tmp_path):
    buffer, data, _ = _collect(tmp_path)
    counts = buffer.balance()
    assert counts == {"positives": 17.0, "negatives": 2.0}
    draws = torch.cat([buffer.sample()["label"] for _ in range(10)])
    assert abs(draws.mean().item() - 0.5) < 0.05
    buffer.save()
    loaded = ExpertBuffer.load(tmp_path / "expert", batch_size=400)
    torch.testing.assert_close(loaded.storage[: len(loaded)]["embedding_paper"], data["embedding_paper"])
    loaded.balance()
    assert abs(torch.cat([loaded.sample()["label"] for _ in range(10)]).mean().item() - 0.5) < 0.05
    small = ExpertBuffer(tmp_path / "small", capacity=len(data), label_key="label_paper")
    small.extend(data, rows_of(data))
    small.save()  # files sized to the samples; load reads their capacity back
    reloaded = ExpertBuffer.load(tmp_path / "small", batch_size=8)
    assert len(reloaded) == len(data) and reloaded.capacity == len(data)
    torch.testing.assert_close(reloaded.storage[: len(reloaded)]["label_paper"], data["label_paper"])
    in_memory = ExpertBuffer.load(tmp_path / "expert", batch_size=400, in_memory=True)
    torch.testing.assert_close(
        in_memory.storage[: len(in_memory)]["embedding_paper"], data["embedding_paper"]
    )
    batch = in_memory.sample()
    torch.testing.assert_close(batch["embedding"], batch["embedding_paper"])  # the label rule's column


def test_single_class_buffer_says_what_to_change(tmp_path):
    buffer, _, _ = _collect(tmp_path, failing=False)  # an expert that never fails: no paper-rule negatives
    with pytest.raises(ValueError, match="raise expert.p_random"):
        buffer.balance()


def test_loading_a_missing_buffer_names_the_stage(tmp_path):
    with pytest.raises(CheckpointError, match="stage=expert"):
        ExpertBuffer.load(tmp_path)
