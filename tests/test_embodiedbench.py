"""The EmbodiedBench adapters against the test double of EBAlfEnv / EBHabEnv, and EmbodiedBench's result files.

The real simulators were not run: ``tests/fake_embodiedbench.py`` follows EmbodiedBench's contract at b247936.
Habitat's episode ``i`` is EmbodiedBench's (the iterator's shuffled order), ``EB_HABITAT_ORDER`` below; the
fidelity fixes each have their own test in ``tests/test_eb_fidelity.py``.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir

from memctrl.config import validate_config
from memctrl.envs.eb_results import EB_RESULT_KEYS, episode_result, summarize_results, write_episode_result
from memctrl.envs.embodiedbench import (
    EBAlfredAdapter,
    EBHabitatAdapter,
    EmbodiedBenchSetupError,
    make_embodiedbench_env,
)
from tests import fake_embodiedbench as fake

INFO_KEYS = {
    "task_success", "task_progress", "last_action_success", "env_feedback", "instruction", "env_step", "action_id",
    "action_description",
}  # fmt: skip
# The dataset index of EmbodiedBench's Habitat episode i in the double (habitat's shuffle with seed 100, by scene).
EB_HABITAT_ORDER = [2, 0, 5, 3, 4, 1]
RECIPES = sorted((Path(__file__).parents[1] / "configs").glob("eb_*.yaml"))


@pytest.fixture
def eb(monkeypatch, tmp_path):
    return fake.install_here(monkeypatch, tmp_path)


def test_subset_names_map_to_each_simulators_spelling(eb):
    assert EBHabitatAdapter("spatial")._env.eval_set == "spatial_relationship"
    assert EBAlfredAdapter("spatial_relationship")._env.eval_set == "spatial"
    assert EBAlfredAdapter("long_horizon")._env.eval_set == "long_horizon"
    with pytest.raises(ValueError, match=r"'spatial_awareness'.*valid: \['base'"):
        EBAlfredAdapter("spatial_awareness")


def test_observation_and_info_follow_the_pipeline_contract(eb):
    env = make_embodiedbench_env("eb_habitat", eval_set="base", resolution=32)
    obs = env.reset(episode_index=0)
    assert obs["head_rgb"].dtype == np.uint8 and obs["head_rgb"].shape == (32, 32, 3)
    assert (obs["description"], obs["env_step"], obs["objects"], obs["carrying"]) == ("", 0, [], None)
    assert env.episode_language_instruction == "Pick up the apple."  # EmbodiedBench's first Habitat episode
    assert env.last_observation is obs and env.current_episode_index == 0
    obs, reward, done, info = env.step("navigate to the table 1", reasoning="{}", context=[{"ignored": True}])
    assert INFO_KEYS <= info.keys() and not done
    assert info["episode_elapsed_seconds"] >= 0.0 and isinstance(info["episode_elapsed_seconds"], float)
    assert info["task_success"] == 0.0 and info["action_id"] == 1 and obs["env_step"] == info["env_step"] == 1
    assert obs["head_rgb"][0, 0, 0] == 12  # the fake's frame for step 1 of dataset episode 2


def test_alfred_rebuilds_its_action_list_on_every_reset(eb):
    env = EBAlfredAdapter("base")
    env.reset(episode_index=0)
    assert len(env.language_skill_set) == 13 and "find a Cabinet_3" not in env.language_skill_set
    # An action of another episode's scene is not an action here: an invalid plan, no env step taken.
    _, reward, _, info = env.step("find a Cabinet_3")
    assert (reward, info["action_id"], info["env_step"], env._env.step_calls) == (-1.0, -1, 0, [])
    env.reset(episode_index=1)
    assert len(env.language_skill_set) == 16 and env.language_skill_set[-3] == "find a Cabinet_3"
    env.step("find a Cabinet_3")
    assert env._env.step_calls == [13]  # a Python int id, EBAlfEnv's `type(action) == int` dispatch
    assert type(env._env.step_calls[0]) is int


def test_habitat_steps_with_int_ids_only(eb):
    env = EBHabitatAdapter("base")
    env.reset(episode_index=1)  # "Move the apple to the sofa."
    for action in ["navigate to the table 1", np.int64(3), 2]:
        env.step(action)
    assert env._env.step_calls == [1, 3, 2] and all(type(a) is int for a in env._env.step_calls)
    _, _, _, info = env.step(99)  # out of range: an invalid plan, not an IndexError in the simulator
    assert info["action_id"] == -1 and len(env._env.step_calls) == 3
    with pytest.raises(TypeError, match="int id or a name"):
        env.step(None)


def test_episode_success_ends_the_episode(eb):
    env = EBHabitatAdapter("base")
    env.reset(episode_index=0)  # "Pick up the apple."
    _, _, done, _ = env.step("navigate to the table 1")
    assert not done
    _, _, done, info = env.step("pick up the apple")
    assert done and info["task_success"] == 1.0 and info["task_progress"] == 1.0
    with pytest.raises(RuntimeError, match="call reset"):
        env.step("pick up the apple")


def test_thirty_env_steps_end_the_episode(eb):
    env = EBAlfredAdapter("base")
    env.reset(episode_index=0)
    for t in range(1, 31):
        _, _, done, info = env.step("find a Fridge")  # always valid, never progresses
        assert done == (t == 30) and info["env_step"] == t


@pytest.mark.parametrize("kind", ["eb_alfred", "eb_habitat"])
def test_ten_invalid_actions_end_the_episode_and_invalid_plans_take_no_env_step(eb, kind):
    env = make_embodiedbench_env(kind, eval_set="base")
    env.reset(episode_index=0)
    failing = "put down the object in hand" if kind == "eb_alfred" else "place at the sofa"
    for _ in range(5):
        _, reward, done, info = env.step("")  # the pipeline's empty/unreadable plan
        assert (reward, done, info["last_action_success"], info["env_step"]) == (-1.0, False, 0.0, 0)
    assert "no action from the available actions" in info["env_feedback"]
    for t in range(1, 6):
        _, _, done, info = env.step(failing)  # failed env steps count in the same budget
        assert info["last_action_success"] == 0.0 and info["env_step"] == t
    assert done and len(env._env.step_calls) == 5


def test_reset_plays_the_requested_episode_and_habitat_seeks_without_rebuilding(eb):
    env = EBHabitatAdapter("base")
    assert env.number_of_episodes == 6
    for index in [2, 0, 3, 3, 1]:
        env.reset(episode_index=index)
        assert env.episode_language_instruction == fake.HABITAT_TASKS[EB_HABITAT_ORDER[index]][0]
    assert env._env.played == [EB_HABITAT_ORDER[i] for i in [2, 0, 3, 3, 1]] and fake.EBHabEnv.instances == 1
    env.reset(episode_index=4)
    env.reset()
    assert env.current_episode_index == 5
    env.reset()
    assert env.current_episode_index == 0  # wraps after the last episode
    with pytest.raises(ValueError, match=r"valid 0\.\.5"):
        env.reset(episode_index=6)


def test_alfred_episode_options_reach_the_env(eb):
    env = EBAlfredAdapter("base", selected_indexes=[2, 0])
    assert env.number_of_episodes == 2
    env.reset(episode_index=1)
    assert env.episode_language_instruction == "Put an apple in the fridge."
    assert EBHabitatAdapter("base", down_sample_ratio=0.5).number_of_episodes == 3
    assert EBHabitatAdapter("base")._env.recording is False  # no per-step video unless asked for
    with pytest.raises(
        TypeError, match=r"unknown options \['start_epi_index'\]; valid: \['down_sample_ratio'"
    ):
        EBHabitatAdapter("base", start_epi_index=3)
    with pytest.raises(ValueError, match="not an EmbodiedBench env"):
        make_embodiedbench_env("eb_navigation")
    with pytest.raises(ValueError, match="split='test'"):
        make_embodiedbench_env("eb_alfred", split="test")


@pytest.fixture
def no_embodiedbench(monkeypatch):
    """No ``embodiedbench`` module imported, before the test and after it."""
    for name in [m for m in sys.modules if m.split(".")[0] == "embodiedbench"]:
        monkeypatch.delitem(sys.modules, name)
    yield
    for name in [m for m in sys.modules if m.split(".")[0] == "embodiedbench"]:
        del sys.modules[name]


def test_missing_install_names_the_setup_step(no_embodiedbench, monkeypatch):
    monkeypatch.setitem(sys.modules, "embodiedbench", None)  # `import embodiedbench` fails
    with pytest.raises(
        EmbodiedBenchSetupError, match=r"EmbodiedBench is not installed.*pip install -e \. --no-deps"
    ):
        EBAlfredAdapter("base")


def test_missing_simulator_names_the_setup_step(no_embodiedbench, monkeypatch, tmp_path):
    module = tmp_path / "embodiedbench" / "envs" / "eb_habitat" / "EBHabEnv.py"
    module.parent.mkdir(parents=True)
    module.write_text("import habitat_sim_not_installed_here\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(
        EmbodiedBenchSetupError,
        match=r"'habitat_sim_not_installed_here'.*Python 3\.9 only.*habitat-sim && pip install -r requirements",
    ):
        EBHabitatAdapter("base")


def test_missing_x_server_names_the_setup_step(eb, tmp_path):
    (eb.x_tmp_dir / ".X11-unix" / "X1").unlink()
    with pytest.raises(EmbodiedBenchSetupError, match=r"X server on display :1.*Xvfb :1"):
        EBAlfredAdapter("base")


def test_missing_alfred_data_names_the_setup_step(eb):
    shutil.rmtree(eb.package / "eb_alfred" / "data" / "json_2.1.0")
    with pytest.raises(
        EmbodiedBenchSetupError, match=r"at commit b247936 they are part of EmbodiedBench's git tree"
    ):
        EBAlfredAdapter("base")


def test_habitat_lfs_pointer_and_missing_scenes_name_the_setup_step(eb):
    pickle = eb.package / "eb_habitat" / "datasets" / "long_horizon.pickle"
    pickle.write_text("version https://git-lfs.github.com/spec/v1\noid sha256:0\nsize 1\n")
    with pytest.raises(EmbodiedBenchSetupError, match="Git-LFS pointer.*git lfs pull"):
        EBHabitatAdapter("long_horizon")
    (eb.package / "eb_habitat" / "data" / "replica_cad").rmdir()
    with pytest.raises(
        EmbodiedBenchSetupError, match=r"rearrange_task_assets.*eb_habitat as the working directory"
    ):
        EBHabitatAdapter("base")


def _play(env, episode_index, actions):
    env.reset(episode_index=episode_index)
    infos = []
    for action in actions:
        _, _, done, info = env.step(action)
        infos.append(info)
        if done:
            break
    return infos


def test_episode_result_has_embodiedbenchs_keys_and_values(eb):
    env = EBHabitatAdapter("base")
    infos = _play(env, 0, ["", "place at the sofa", "navigate to the table 1", "pick up the apple"])
    result = episode_result(infos)
    assert set(EB_RESULT_KEYS) <= result.keys() and "subgoal_reward" in result  # EB-Habitat's extra key
    assert result["task_success"] == 1.0 and result["num_steps"] == 3  # the invalid plan took no env step
    assert result["num_invalid_actions"] == 2 and result["planner_output_error"] == 1
    assert result["planner_steps"] == 4 and result["num_invalid_action_ratio"] == pytest.approx(2 / 3)
    assert result["reward"] == pytest.approx((-1.0 - 0.05 + 5.0 + 5.0) / 4)
    assert result["instruction"] == "Pick up the apple." and result["empty_plan"] == 0
    assert episode_result(infos, planner_steps=2)["planner_steps"] == 2


def test_result_files_and_summary_success_rate(eb, tmp_path):
    env = EBAlfredAdapter("base")
    results = tmp_path / "run" / "base" / "results"
    won = _play(env, 2, ["find a Apple", "pick up the Apple"])
    lost = _play(env, 0, ["find a Apple", "drop the object in hand"])
    assert (
        write_episode_result(results, 2, won).name == "episode_3_final_res.json"
    )  # EmbodiedBench's 1-based i
    write_episode_result(results, 0, lost)
    saved = json.loads((results / "episode_3_final_res.json").read_text())
    assert saved["task_success"] == 1.0 and "subgoal_reward" not in saved
    summary = summarize_results(results)
    assert summary["success_rate"] == 0.5 and summary["num_episodes"] == 2
    assert summary["task_progress"] == pytest.approx((1.0 + 1 / 5) / 2)
    assert json.loads((results.parent / "memctrl_summary.json").read_text()) == summary
    assert json.loads((results / "summary.json").read_text()) == {"task_progress": summary["task_progress"]}
    with pytest.raises(ValueError, match="at least one step"):
        episode_result([])


@pytest.mark.parametrize("recipe", RECIPES, ids=[p.stem for p in RECIPES])
def test_recipe_env_and_expert_blocks_build(eb, recipe, monkeypatch, tmp_path):
    from memctrl.experts import OpenAIExpert
    from memctrl.factories import make_expert
    from memctrl.rundir import RunDir

    with initialize_config_dir(config_dir=str(recipe.parent), version_base=None):
        cfg = compose(config_name=recipe.stem)
    assert cfg.backbone.kind == "hf" and cfg.backbone.model and cfg.output_dir == f"outputs/{recipe.stem}"
    validate_config(cfg)
    env = make_embodiedbench_env(
        cfg.env.kind, eval_set=cfg.subsets[0], split="train", resolution=cfg.env.resolution
    )
    assert env.reset()["head_rgb"].shape == (cfg.env.resolution, cfg.env.resolution, 3)
    monkeypatch.setenv(cfg.expert.api_key_env, "sk-recipe-test")
    assert isinstance(make_expert(cfg, RunDir(tmp_path), seed=0).expert, OpenAIExpert)


def test_there_is_a_recipe_per_backbone_and_simulator():
    assert [p.stem for p in RECIPES] == [
        "eb_alfred_gemma3_12b", "eb_alfred_qwen2_5_vl_7b", "eb_habitat_gemma3_12b", "eb_habitat_qwen2_5_vl_7b",
    ]  # fmt: skip


def test_memory_control_env_runs_over_an_adapter(eb):
    from memctrl.envs.memory_env import MemoryControlEnv
    from tests.fakes import EchoBackbone

    envs = [EBHabitatAdapter("base", resolution=8) for _ in range(2)]
    env = MemoryControlEnv(envs, EchoBackbone(), horizon=2, memory_rule=False, episodes="sequential")
    rollout = env.rollout(5)
    # EchoBackbone acts with skill len(context) % 8 <= 2: always a "navigate to" action, valid, never a success.
    assert rollout["next", "reward"].eq(1.0).all()
    assert [e.current_episode_index for e in envs] == [0, 1] and [e._env_step for e in envs] == [5, 5]


def test_a_recipe_without_embodiedbench_stops_with_one_line_and_no_traceback(tmp_path):
    import os
    import subprocess

    from tests.tiny_models import tiny_model_dir

    model = tiny_model_dir("qwen2_5_vl")
    cmd = [sys.executable, "-m", "memctrl.train", "--config-name", "eb_alfred_qwen2_5_vl_7b", f"backbone.model={model}",
           "backbone.device=cpu", "backbone.dtype=float32", f"output_dir={tmp_path}", "progress=false"]  # fmt: skip
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run(cmd, cwd=root, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "HYDRA_FULL_ERROR": "0"})  # fmt: skip
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("error: ") and "EmbodiedBench is not installed" in last
