"""The EmbodiedBench fidelity fixes (issue 18), each against the double of EmbodiedBench b247936.

Episode order, empty plans, simulator exceptions, install hints, result values and import side effects; the
prompt is in ``tests/test_eb_prompts.py``.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import pytest
from hydra import initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.version import getbase
from packaging.version import Version

from memctrl.envs import embodiedbench
from memctrl.envs.eb_results import episode_result, summarize_results, write_episode_result
from memctrl.envs.embodiedbench import (
    EBAlfredAdapter,
    EBHabitatAdapter,
    EmbodiedBenchSetupError,
    EmbodiedBenchSimulatorError,
    classify_unplayable,
    make_embodiedbench_env,
)
from tests import fake_embodiedbench as fake

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
EMPTY = json.dumps({"visual_state_description": "", "reasoning_and_reflection": "done", "language_plan": "",
                    "executable_plan": []})  # fmt: skip
UNKNOWN_ACTION = json.dumps({"executable_plan": [{"action_id": 99, "action_name": "fly to the moon"}]})


@pytest.fixture
def eb(monkeypatch, tmp_path):
    installed = fake.install(monkeypatch, tmp_path / "site")
    monkeypatch.setattr(embodiedbench, "X_TMP_DIR", str(installed.x_tmp_dir))
    run_dir = tmp_path / "run"  # the user's working directory: nothing may appear in it
    run_dir.mkdir()
    monkeypatch.chdir(run_dir)
    installed.run_dir = run_dir
    return installed


# -- 1. Habitat episode order ---------------------------------------------------------------------------------


def test_habitat_episode_i_is_embodiedbenchs_episode_i(eb):
    # EmbodiedBench's evaluator: a fresh EBHabEnv, reset() over and over.
    reference = fake.EBHabEnv("base")
    eb_order = []
    for _ in range(int(reference.number_of_episodes)):
        reference.reset()
        eb_order.append(reference.episode_language_instruction)
    dataset_order = [task[0] for task in fake.HABITAT_TASKS]
    assert eb_order != dataset_order  # the shuffle moves episodes: the test would catch dataset order
    env = EBHabitatAdapter("base")
    for index in [3, 0, 5, 1, 4, 2, 0]:
        env.reset(episode_index=index)
        assert env.episode_language_instruction == eb_order[index]
    _, _, _, info = env.step("navigate to the sofa")
    assert info["eb_episode"] == 1  # EmbodiedBench's file for its episode 0 is episode_1_final_res.json


# -- 2. Empty plans -------------------------------------------------------------------------------------------


def test_an_empty_plan_ends_the_episode_as_embodiedbench_does(eb):
    env = EBHabitatAdapter("base")
    env.reset(episode_index=1)  # "Move the apple to the sofa."
    _, _, _, first = env.step("navigate to the table 1")
    assert first["task_progress"] == 0.25
    _, reward, done, info = env.step("", reasoning=EMPTY)
    assert done and reward == 0.0 and info["action_id"] == -2 and info["action_description"] == "empty plan"
    assert (
        env._env._cur_invalid_actions == 0 and len(env._env.step_calls) == 1
    )  # no invalid count, no env step
    result = episode_result([first, info])
    assert result["empty_plan"] == 1 and result["num_invalid_actions"] == 0
    assert result["reward"] == first["reward"]  # the -2 plan adds no reward
    # The evaluator's placeholder info after a -2 plan reads task_progress / subgoal_reward as 0.
    assert result["task_progress"] == 0 and result["subgoal_reward"] == 0 and result["num_steps"] == 1
    with pytest.raises(RuntimeError, match="call reset"):
        env.step("navigate to the sofa")


def test_empty_plan_invalid_keeps_the_episode_going(eb):
    env = make_embodiedbench_env("eb_alfred", empty_plan="invalid")
    env.reset(episode_index=0)
    _, reward, done, info = env.step("", reasoning=EMPTY)
    assert (reward, done, info["action_id"], info["output_format_error"]) == (-1.0, False, -1, False)
    with pytest.raises(ValueError, match=r"empty_plan='stop' is not one of \('end', 'invalid'\)"):
        EBAlfredAdapter("base", empty_plan="stop")


def test_an_empty_plan_from_the_agent_ends_the_memory_env_episode(eb):
    from memctrl.envs.memory_env import MemoryControlEnv
    from tests.fakes import EchoBackbone

    class EmptyPlanner(EchoBackbone):
        def act(self, observation, instruction, context, action_names):
            return EMPTY

    env = MemoryControlEnv([EBAlfredAdapter("base", resolution=8)], EmptyPlanner(), horizon=2,
                           memory_rule=False, episodes="sequential")  # fmt: skip
    rollout = env.rollout(3, break_when_any_done=True)
    assert rollout.shape[-1] == 1 and rollout["next", "done"].all()
    assert [info["action_id"] for info in env.finished_infos[0]] == [-2]


def test_unplayable_responses_are_classified_as_embodiedbenchs_planner_does():
    assert classify_unplayable(EMPTY) == "empty_plan"
    assert (
        classify_unplayable("```json\n" + EMPTY + "\n```") == "empty_plan"
    )  # fences removed, as RemoteModel
    assert classify_unplayable(UNKNOWN_ACTION) == "invalid_action"
    for text in ["", "I would pick up the apple.", '{"plan": []}', '{"executable_plan": [{"action_name": "x"}]}',
                 "{'executable_plan': []}", '["executable_plan"]']:  # fmt: skip
        assert classify_unplayable(text) == "output_format_error", text


# -- 3. The prompt (EmbodiedBench's own: tests/test_eb_prompts.py) ---------------------------------------------


def test_babyai_ebs_prompt_keeps_its_own_rules_apart_from_embodiedbenchs():
    import memctrl.envs.babyai  # noqa: F401  (registers BabyAI-EB's skill rules, as playing it does)
    from memctrl.backbones import prompts

    text = prompts.episode_text(
        "open the red door.", ["turn left", "open the red door", "go through the red door"]
    )
    assert (
        "a locked door opens only while you carry a key of its colour." in text
    )  # BabyAI-EB's rule stays here
    assert (
        "Task Execution Example" not in text and "Multiple Instances" not in text
    )  # none of EB-ALFRED's text


def test_each_action_set_gets_the_skill_rules_its_env_registered(monkeypatch):
    from memctrl.backbones import prompts

    alfred = ["find a Apple", "pick up the Apple", "open the Fridge", "slice the Apple"]
    text = prompts.describe_skills(alfred)
    assert "Find: go to the named object" in text and "Slice:" in text
    assert "locked door" not in text and "Go through" not in text  # none of BabyAI-EB's rules
    # A table registered by another env is chosen for the names it describes best; ties go to the first by name.
    monkeypatch.setitem(
        prompts.SKILL_RULES, "aaa_toy", {("slice",): "Slice: the toy's rule.", ("wave",): "Wave."}
    )
    assert "Slice: the toy's rule." not in prompts.describe_skills(alfred)  # EB's table describes all four
    assert (
        prompts.describe_skills(["slice the Apple", "wave the flag"]).count("•") == 3
    )  # the toy's two + the end
    assert "Slice: the toy's rule." in prompts.describe_skills(
        ["slice the Apple"]
    )  # a tie: aaa_toy sorts first


# -- 4. Simulator exceptions ----------------------------------------------------------------------------------


def test_a_step_that_raises_is_retried(eb):
    env = EBAlfredAdapter("base", step_retries=2, retry_delay_s=0)
    env.reset(episode_index=0)
    env._env.step_failures = 2
    _, _, done, info = env.step("find a Apple")
    assert not done and info["last_action_success"] == 1.0 and info["simulator_retries"] == 2
    assert env._env.step_calls == [0, 0, 0]


def test_a_step_that_keeps_failing_ends_the_episode_and_is_recorded(eb, tmp_path):
    results = tmp_path / "out" / "base" / "results"
    env = EBHabitatAdapter("base", step_retries=1, retry_delay_s=0)
    env.reset(episode_index=0)
    _, _, _, won = env.step("navigate to the table 1")
    _, _, done, won2 = env.step("pick up the apple")
    assert done
    first = write_episode_result(results, 0, [won, won2])
    env.reset(episode_index=1)
    _, _, _, ok = env.step("navigate to the table 1")
    env._env.step_failures = 5
    _, reward, done, failed = env.step("pick up the apple")
    assert done and reward == 0.0 and "EGL context lost" in failed["simulator_error"]
    assert failed["simulator_error"].count("RuntimeError") == 2  # the try and one retry
    saved = json.loads(write_episode_result(results, 1, [ok, failed]).read_text())
    assert "EGL context lost" in saved["simulator_error"] and saved["task_progress"] == 0.25
    assert saved["reward"] == ok["reward"] and saved["num_invalid_actions"] == 0
    assert json.loads(first.read_text())["task_success"] == 1.0  # the episode written before is intact
    assert summarize_results(results)["simulator_failures"] == 1
    env._env.step_failures = 0
    env.reset(episode_index=2)  # the next episode plays


def test_a_reset_that_keeps_failing_raises_after_the_retries(eb, monkeypatch):
    env = EBAlfredAdapter("base", step_retries=1, retry_delay_s=0)

    def broken_reset():
        raise TimeoutError("scene did not load")

    monkeypatch.setattr(env._env, "reset", broken_reset)
    with pytest.raises(
        EmbodiedBenchSimulatorError, match=r"episode 1 failed to reset 2 times.*scene did not load"
    ):
        env.reset(episode_index=1)


# -- 5. Install instructions ----------------------------------------------------------------------------------


def test_a_missing_alfred_dependency_names_every_extra_pin(monkeypatch, tmp_path):
    for name in [m for m in sys.modules if m.split(".")[0] == "embodiedbench"]:
        monkeypatch.delitem(sys.modules, name)
    module = tmp_path / "embodiedbench" / "envs" / "eb_alfred" / "EBAlfEnv.py"
    module.parent.mkdir(parents=True)
    module.write_text("import revtok_not_installed_here\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        with pytest.raises(EmbodiedBenchSetupError, match=r"revtok_not_installed_here.*ai2thor==2\.1\.0 revtok==0\.0\.3 "
                                                          r"vocab==0\.0\.5 progressbar2==4\.5\.0 opencv-python"):  # fmt: skip
            EBAlfredAdapter("base")
    finally:
        for name in [m for m in sys.modules if m.split(".")[0] == "embodiedbench"]:
            del sys.modules[name]


# -- 6. Result files ------------------------------------------------------------------------------------------


def test_results_after_a_final_invalid_plan_read_as_embodiedbenchs(eb):
    env = EBHabitatAdapter("base")
    env.reset(episode_index=1)
    infos = [env.step("navigate to the table 1")[3], env.step("pick up the apple")[3]]
    assert infos[-1]["task_progress"] == 0.5
    responses = ["not json"] * 4 + [UNKNOWN_ACTION] * 4
    for text in responses:
        infos.append(env.step("", reasoning=text)[3])
    infos.append(env.step(99)[3])  # an out-of-range id: EmbodiedBench's -1 without an output error
    _, _, done, last = env.step("", reasoning=UNKNOWN_ACTION)
    infos.append(last)
    assert done and env._env._cur_invalid_actions == 10
    result = episode_result(infos)
    assert result["task_progress"] == 0 and result["subgoal_reward"] == 0 and result["task_success"] == 0
    assert result["planner_output_error"] == 4 and result["num_invalid_actions"] == 10
    assert result["num_steps"] == 2 and result["reward"] == pytest.approx((5.0 + 5.0 - 10) / 12)


def test_result_files_are_named_as_embodiedbench_names_them_under_selected_indexes(eb, tmp_path):
    env = EBAlfredAdapter("base", selected_indexes=[2, 0])
    env.reset(episode_index=0)
    infos = [env.step("find a Apple")[3], env.step("pick up the Apple")[3]]
    assert (
        write_episode_result(tmp_path, 0, infos).name == "episode_3_final_res.json"
    )  # selected_indexes[0] + 1


def test_summary_json_is_embodiedbenchs_and_ours_sits_beside_the_results(eb, tmp_path):
    results = tmp_path / "base" / "results"
    env = EBAlfredAdapter("base")
    for index, actions in [
        (0, ["find a Apple", "pick up the Apple"]),
        (2, ["find a Apple", "pick up the Apple"]),
    ]:
        env.reset(episode_index=index)
        write_episode_result(results, index, [env.step(a)[3] for a in actions])
    ours = summarize_results(results)
    # average_json_values(results, output_file='summary.json') at b247936: selected_key='task_progress', indent 4.
    assert (results / "summary.json").read_text() == json.dumps({"task_progress": (0.4 + 1.0) / 2}, indent=4)
    assert sorted(p.name for p in results.iterdir()) == ["episode_1_final_res.json", "episode_3_final_res.json",
                                                         "summary.json"]  # fmt: skip
    assert json.loads((tmp_path / "base" / "memctrl_summary.json").read_text()) == ours
    assert ours["success_rate"] == 0.5 and ours["num_episodes"] == 2 and ours["empty_plan_episodes"] == 0


def test_elapsed_seconds_hold_embodiedbenchs_value_and_type_per_env(eb, monkeypatch):
    clock = [1000.0]  # seconds; time.time() reads it, so every elapsed time below is exact
    monkeypatch.setattr(time, "time", lambda: clock[0])
    raw = fake.EBHabEnv("base")
    raw.reset()
    assert raw.step(1)[3]["episode_elapsed_seconds"] == (0.0,)  # the double returns EBHabEnv's 1-tuple
    habitat, alfred = EBHabitatAdapter("base"), EBAlfredAdapter("base")
    habitat.reset(episode_index=1)
    alfred.reset(episode_index=0)
    clock[0] += 2.5
    _, _, _, stepped = habitat.step("navigate to the table 1")
    assert stepped["episode_elapsed_seconds"] == 2.5 and stepped["eb_episode_elapsed_seconds"] == [2.5]
    _, _, _, found = alfred.step("find a Apple")
    assert found["episode_elapsed_seconds"] == found["eb_episode_elapsed_seconds"] == 2.5
    assert type(found["eb_episode_elapsed_seconds"]) is float
    clock[0] += 1.0
    # After a -1 / -2 plan the evaluator falls back to `time.time() - env._episode_start_time`: a float.
    _, _, _, invalid = habitat.step("", reasoning=UNKNOWN_ACTION)
    _, _, _, empty = alfred.step("", reasoning=EMPTY)
    assert invalid["eb_episode_elapsed_seconds"] == empty["eb_episode_elapsed_seconds"] == 3.5
    assert invalid["episode_elapsed_seconds"] == empty["episode_elapsed_seconds"] == 3.5


def test_result_files_hold_embodiedbenchs_elapsed_seconds(eb, monkeypatch, tmp_path):
    clock = [1000.0]
    monkeypatch.setattr(time, "time", lambda: clock[0])
    results = tmp_path / "base" / "results"
    habitat = EBHabitatAdapter("base")
    habitat.reset(episode_index=0)  # "Pick up the apple.": two env steps, the second ends it
    clock[0] += 2.0
    won = [habitat.step("navigate to the table 1")[3], habitat.step("pick up the apple")[3]]
    habitat.reset(episode_index=1)
    clock[0] += 4.0
    ended_by_empty_plan = [habitat.step("navigate to the table 1")[3], habitat.step("", reasoning=EMPTY)[3]]
    first = json.loads(write_episode_result(results, 0, won).read_text())
    second = json.loads(write_episode_result(results, 1, ended_by_empty_plan).read_text())
    assert first["episode_elapsed_seconds"] == [2.0]  # EB-Habitat's file: json's list of the 1-tuple
    assert second["episode_elapsed_seconds"] == 4.0  # the evaluator's placeholder after a -2 plan
    assert summarize_results(results)["episode_elapsed_seconds"] == 3.0  # ours reads [2.0] as 2.0
    alfred = EBAlfredAdapter("base")
    alfred.reset(episode_index=2)
    clock[0] += 1.5
    infos = [alfred.step("find a Apple")[3], alfred.step("pick up the Apple")[3]]
    saved = json.loads(write_episode_result(tmp_path / "alfred", 2, infos).read_text())
    assert saved["episode_elapsed_seconds"] == 1.5 and saved["task_success"] == 1.0  # EB-ALFRED's: a float


# -- 7. Import side effects -----------------------------------------------------------------------------------


def _search_path_providers() -> list[str]:
    """The providers of the search path a Hydra initialized now gets (plugins add theirs at initialization)."""
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        return [
            element.provider
            for element in GlobalHydra.instance().hydra.config_loader.get_search_path().get_path()
        ]


def test_the_double_has_embodiedbenchs_side_effects(eb, tmp_path):
    import importlib

    importlib.import_module("embodiedbench.envs.eb_alfred.EBAlfEnv")
    assert (eb.run_dir / "data").is_symlink()  # what an unguarded import leaves in the working directory
    os.unlink(eb.run_dir / "data")
    providers = _search_path_providers()
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.2"):
        env = fake.EBHabEnv("base")
        assert not GlobalHydra.instance().is_initialized()
        assert getbase() == Version("1.3")  # habitat.get_config composes with version_base=None
    assert env.config.habitat.seed == 100  # composed from habitat's folder, found through the plugin
    assert "habitat" not in providers and _search_path_providers() == [*providers[:-1], "habitat", "schema"]


@pytest.mark.parametrize("kind", ["eb_alfred", "eb_habitat"])
def test_building_an_adapter_leaves_no_files_and_hydra_as_it_was(eb, kind):
    providers = _search_path_providers()
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.2"):
        hydra = GlobalHydra.instance().hydra
        env = make_embodiedbench_env(kind)
        env.reset(episode_index=0)
        env.step(env.language_skill_set[0])
        assert GlobalHydra.instance().hydra is hydra and getbase() == Version("1.2")
    assert _search_path_providers() == providers  # habitat's plugin is not left registered
    assert list(eb.run_dir.iterdir()) == [] and Path.cwd() == eb.run_dir
    assert not (eb.package / "eb_habitat" / "data").is_symlink()
    if kind == "eb_habitat":  # a second build composes habitat's config again, with its plugin
        assert EBHabitatAdapter("base")._env.config.habitat.seed == 100


def test_an_empty_plan_from_the_expert_ends_the_expert_episode(eb):
    from collectors.expert import collect_expert_episodes
    from memctrl.experts.base import FallibleExpert, PlanningExpert
    from tests.fakes import EchoBackbone

    class EmptyPlanExpert(PlanningExpert):
        def respond(self, observation, instruction, history, action_names):
            return EMPTY

    env = EBAlfredAdapter("base", resolution=8)
    expert = FallibleExpert(EmptyPlanExpert(), p_random=0.0)
    _, rows, stats = collect_expert_episodes(
        env, expert, EchoBackbone(), num_episodes=1, label_rules=["paper"]
    )
    assert len(rows) == 1 and stats["success"] == 0.0  # one step: EB's -2 plan ends the episode at once
    assert rows[0]["action"] == "" and not rows[0]["valid"]
