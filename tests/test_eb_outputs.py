"""What MemCtrl writes for EmbodiedBench (issue 29, items 4-7): result files EmbodiedBench's own summarizer reads,
training episodes apart from the eval episodes, all six subsets, on the double of EmbodiedBench b247936
(``tests/fake_embodiedbench.py``; docs/embodiedbench.md, "Result files, splits and subsets").

``average_json_values`` below is EmbodiedBench's summarizer, ``embodiedbench/evaluator/summarize_result.py`` at
b247936, lines 6-35, line for line but for its prints (kept where they can raise: line 13 indexes
``json_file.split('running/')[1]`` and line 16 ``data[selected_key]``).
"""

from __future__ import annotations

import glob
import json
import os
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from memctrl.config import ALL_SUBSETS, resolve_subsets, subset_names, validate_config
from memctrl.envs import embodiedbench
from memctrl.envs.embodiedbench import (
    EVAL_SETS,
    EmbodiedBenchSetupError,
    alfred_train_episodes,
    eb_subset_name,
    make_embodiedbench_env,
)
from memctrl.errors import ConfigError
from memctrl.evaluation import evaluate_methods
from memctrl.factories import make_embodied_env
from memctrl.rundir import RunDir, differences
from memctrl.train import train
from tests import fake_embodiedbench as fake

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
MODEL = "Qwen/Qwen2.5-VL-7B-Instruct"


def average_json_values(
    json_dir, target_file="*.json", output_file="summary_all.json", selected_key="task_progress"
):
    """EmbodiedBench's ``evaluator/summarize_result.py``, lines 6-35 (b247936)."""
    values_sum = {}
    counts = {}

    json_files = (glob.glob(os.path.join(json_dir, target_file)) + glob.glob(os.path.join(json_dir, "*", target_file))
                  + glob.glob(os.path.join(json_dir, "*", "*", target_file)))  # fmt: skip
    for json_file in json_files:
        json_file.split("running/")[1]  # line 13: print(json_file.split('running/')[1])
        with open(json_file) as f:
            data = json.load(f)
            data[selected_key] if selected_key is not None else data  # line 16: print(...)
            for key, value in data.items():
                if selected_key is not None and key != selected_key:
                    continue
                if type(value) == str:  # noqa: E721 (EmbodiedBench's test)
                    continue

                if isinstance(value, list) and len(value) == 1:
                    value = value[0]
                if key not in values_sum:
                    values_sum[key] = 0.0
                    counts[key] = 0
                values_sum[key] += value
                counts[key] += 1

    averages = {key: values_sum[key] / counts[key] for key in values_sum}
    with open(os.path.join(json_dir, output_file), "w") as f:
        json.dump(averages, f, indent=4)
    return averages  # (EmbodiedBench's returns None; the file holds the same dict)


@pytest.fixture
def eb(monkeypatch, tmp_path):
    installed = fake.install(monkeypatch, tmp_path / "site")
    monkeypatch.setattr(embodiedbench, "X_TMP_DIR", str(installed.x_tmp_dir))
    monkeypatch.chdir(tmp_path)
    return installed


def eb_config(tmp_path: Path, kind: str, *overrides: str):
    with initialize_config_dir(config_dir=str(CONFIGS), version_base=None):
        cfg = compose(config_name="default", overrides=[
            f"env=eb_{kind}", "backbone=hf", f"backbone.model={MODEL}", "expert=openai",
            "expert.base_url=http://localhost:1", "expert.model=gpt-4o", "expert.labels=[paper]", "online.init=scratch",
            f"output_dir={tmp_path / 'run'}", "progress=false", "logger.backend=", "eval.num_envs=1", *overrides,
        ])  # fmt: skip
    validate_config(cfg)
    return resolve_subsets(cfg)


class GoalAgent:
    """Knows each episode's goal (the double's tables) and plays its step ``len(context)``: only a memory that keeps
    the steps gets past the first one. On subset ``s`` it stops after ``LIMITS[s]`` goal steps and plays an action
    that is always valid until the 30 steps run out, so subsets end with different success and progress."""

    embedding_dim = 4
    embeds_context = False
    embeds_action = False
    LIMITS = {"base": 9, "common_sense": 1, "complex_instruction": 2, "spatial": 3, "spatial_relationship": 3,
              "visual_appearance": 0, "long_horizon": 4}  # fmt: skip
    GOALS = {instruction: goal for instruction, goal, *_ in [*fake.ALFRED_TASKS, *fake.HABITAT_TASKS]}

    def act_and_embed(self, observations, instructions, contexts, action_names):
        responses = []
        for observation, instruction, context, names in zip(observations, instructions, contexts, action_names,
                                                            strict=True):  # fmt: skip
            goal, step = self.GOALS[instruction], len(context)
            filler = "find a Fridge" if "find a Fridge" in names else "navigate to the sofa"
            name = goal[step] if step < min(len(goal), self.LIMITS[observation["eval_set"]]) else filler
            plan = [{"action_id": names.index(name), "action_name": name}]
            responses.append(json.dumps({"executable_plan": plan}))
        embeddings = [self.embed(o, i) for o, i in zip(observations, instructions, strict=True)]
        return responses, torch.stack(embeddings)

    def embed(self, observation, instruction, context=(), action=None, *, action_names=None):
        return torch.full((self.embedding_dim,), float(observation["env_step"] + 1))

    def should_keep_batch(self, observations, instructions, contexts):
        return [True] * len(observations)

    def reseed(self, seed):
        pass


# -- 1. Result files EmbodiedBench's summarizer reads --------------------------------------------------------------


@pytest.mark.parametrize("kind", ["alfred", "habitat"])
def test_ebs_summarizer_reads_our_result_folders_and_gets_our_numbers(eb, tmp_path, kind):
    cfg = eb_config(tmp_path, kind, "subsets=all", "eval.episodes=3", "eval.methods=[none,complete]")
    results = evaluate_methods(cfg, backbone=GoalAgent())
    eb_names = fake.ALFRED_EVAL_SETS if kind == "alfred" else fake.HABITAT_EVAL_SETS
    for method, summary in results["methods"].items():
        run_dir = RunDir(cfg.output_dir).eb_results("h8", f"eb_{kind}", "Qwen2.5-VL-7B-Instruct", method)
        relative = run_dir.relative_to(cfg.output_dir).as_posix()
        assert relative == f"eval/h8/running/eb_{kind}/Qwen2.5-VL-7B-Instruct_{method}"
        folders = sorted(p.name for p in run_dir.iterdir() if p.is_dir())
        assert folders == sorted(eb_names)  # EmbodiedBench's subset names
        for subset in ALL_SUBSETS:
            results_dir = run_dir / eb_subset_name(f"eb_{kind}", subset) / "results"
            # As EmbodiedBench's evaluator calls it after each subset (selected_key='task_progress'): summary.json.
            ours = json.loads((results_dir / "summary.json").read_text())
            assert average_json_values(str(results_dir), output_file="eb.json") == pytest.approx(ours)
            # Its success rate, the mean task_success (what later versions' selected_key=None averages too).
            eb_success = average_json_values(str(results_dir), "*_final_res.json", "eb.json", "task_success")
            assert eb_success["task_success"] == pytest.approx(summary["success"][subset])
            (results_dir / "eb.json").unlink()
        # Over a run's folder, the CLI's --target_file averages every subset's episodes: our average.
        pooled = average_json_values(str(run_dir), "*_final_res.json", "eb.json", "task_success")
        assert pooled["task_success"] == pytest.approx(summary["success"]["avg"])
    success = {m: [results["methods"][m]["success"][s] for s in ALL_SUBSETS] for m in ("none", "complete")}
    # Success iff a goal fits the subset's limit: ALFRED's first three goals are 5, 5, 2 steps, Habitat's 2, 4, 4.
    long_horizon = 1 / 3 if kind == "alfred" else 1.0
    assert success["none"] == [0.0] * 6 and success["complete"] == [1.0, 0.0, 1 / 3, 1 / 3, long_horizon, 0.0]
    assert "| Spatial | Long | Visual |" in (Path(cfg.output_dir) / "results.md").read_text()
    # MemCtrl's old layout, eval/h8/<method>/<subset>/results, had no running/ in it: line 13 raised.
    old = tmp_path / "old" / "eval" / "h8" / "none" / "base" / "results"
    old.mkdir(parents=True)
    (old / "episode_1_final_res.json").write_text((results_dir / "episode_1_final_res.json").read_text())
    with pytest.raises(IndexError):
        average_json_values(str(old))


def test_a_cached_summary_without_its_result_folder_is_evaluated_again(eb, tmp_path):
    cfg = eb_config(tmp_path, "habitat", "eval.episodes=2", "subsets=[spatial]", "eval.methods=[complete]")
    first = evaluate_methods(cfg, backbone=GoalAgent())
    run_dir = RunDir(cfg.output_dir).eb_results("h8", "eb_habitat", "Qwen2.5-VL-7B-Instruct", "complete")
    written = sorted(
        p.relative_to(run_dir / "spatial_relationship").as_posix() for p in run_dir.rglob("*.json")
    )
    assert written == ["memctrl_summary.json", "results/episode_1_final_res.json",
                       "results/episode_2_final_res.json", "results/summary.json"]  # fmt: skip
    run_dir.rename(run_dir.with_name("elsewhere"))  # as a run evaluated with the earlier layout has it
    assert evaluate_methods(cfg, backbone=GoalAgent())["methods"] == first["methods"]
    assert (
        sorted(p.relative_to(run_dir / "spatial_relationship").as_posix() for p in run_dir.rglob("*.json"))
        == written
    )


# -- 2. Training episodes apart from the eval episodes -------------------------------------------------------------


def test_habitat_trains_on_train_validation_and_evaluates_on_the_subset(eb):
    train_env = make_embodiedbench_env("eb_habitat", eval_set="spatial", split="train")
    eval_env = make_embodiedbench_env("eb_habitat", eval_set="spatial", split="eval")
    assert train_env._env.eval_set == "train_validation" and eval_env._env.eval_set == "spatial_relationship"
    assert train_env.number_of_episodes == len(fake.HABITAT_TRAIN_TASKS) == 3
    played = set()
    for index in range(train_env.number_of_episodes):
        observation = train_env.reset(episode_index=index)
        assert observation["eval_set"] == "spatial_relationship"  # the subset's, which picks the prompt
        played.add(train_env.episode_language_instruction)
    assert played == {task[0] for task in fake.HABITAT_TRAIN_TASKS}
    assert not played & {task[0] for task in fake.HABITAT_TASKS}
    assert "train_validation" not in fake.HABITAT_EVAL_SETS  # EBHabEnv's ValidEvalSets, put back as it was
    (eb.package / "eb_habitat" / "datasets" / "train_validation.pickle").unlink()
    with pytest.raises(EmbodiedBenchSetupError, match=r"train_validation\.pickle.*git lfs pull"):
        make_embodiedbench_env("eb_habitat", eval_set="base", split="train")


def test_alfred_trains_on_the_trajectories_no_subset_plays(eb):
    env = make_embodiedbench_env("eb_alfred", eval_set="long_horizon", split="train", selected_indexes=[2])
    tasks = sorted(fake.ALFRED_TRAIN_TASKS)  # sorted by trajectory, then annotation
    assert env._env.dataset[:2] == [{"task": tasks[0], "repeat_idx": 0}, {"task": tasks[0], "repeat_idx": 1}]
    assert env.number_of_episodes == 4  # selected_indexes picks eval episodes only
    instructions = []
    for index in range(4):
        env.reset(episode_index=index)
        instructions.append(env.episode_language_instruction)
        _, _, _, info = env.step("find a Apple")
        assert info["eb_episode"] == index + 1
    assert instructions == [*fake.ALFRED_TRAIN_TASKS[tasks[0]][0], *fake.ALFRED_TRAIN_TASKS[tasks[1]][0]]
    splits = json.loads(Path(fake.ALFRED_SPLIT_PATH).read_text())
    assert not {e["task"] for e in env._env.dataset} & {e["task"] for s in splits.values() for e in s}
    assert make_embodiedbench_env("eb_alfred", eval_set="base").number_of_episodes == len(fake.ALFRED_TASKS)
    every_trajectory = {"base": [{"task": t} for t in [*fake.ALFRED_TRAJECTORIES, *fake.ALFRED_TRAIN_TASKS]]}
    Path(fake.ALFRED_SPLIT_PATH).write_text(json.dumps(every_trajectory))
    with pytest.raises(EmbodiedBenchSetupError, match=r"no training episodes: set env.train_on_eval=true"):
        alfred_train_episodes(Path(fake.ALFRED_SPLIT_PATH), Path(fake.ALFRED_DATASET_PATH))


@pytest.mark.parametrize("kind", ["alfred", "habitat"])
def test_no_head_trains_on_its_eval_episodes_unless_the_paper_protocol_is_asked(eb, tmp_path, kind):
    eval_instructions = {task[0] for task in (fake.ALFRED_TASKS if kind == "alfred" else fake.HABITAT_TASKS)}

    def instructions(cfg, split):
        env = make_embodied_env(cfg.env, eval_set="base", split=split)
        played = set()
        for index in range(env.number_of_episodes):
            env.reset(episode_index=index)
            played.add(env.episode_language_instruction)
        return played

    held_out = eb_config(tmp_path, kind)
    assert held_out.env.train_on_eval is False  # the default
    assert instructions(held_out, "eval") == eval_instructions
    assert not instructions(held_out, "train") & eval_instructions  # the expert's and online RL's episodes
    paper = eb_config(tmp_path, kind, "env.train_on_eval=true")
    assert instructions(paper, "train") == eval_instructions
    with pytest.raises(ConfigError, match="env.train_on_eval must be true"):
        eb_config(tmp_path, kind, "env.train_on_eval=sometimes")


def test_results_say_which_protocol_trained_the_heads(eb, tmp_path):
    for train_on_eval, protocol in [("false", "held_out"), ("true", "paper")]:
        cfg = eb_config(tmp_path / protocol, "habitat", f"env.train_on_eval={train_on_eval}", "eval.episodes=1",
                        "subsets=[base]", "eval.methods=[none]")  # fmt: skip
        evaluate_methods(cfg, backbone=GoalAgent())
        run = Path(cfg.output_dir)
        assert json.loads((run / "results.json").read_text())["protocol"] == protocol
        assert f"Protocol: **{protocol}**" in (run / "results.md").read_text()
    assert "not a held-out estimate" in (run / "results.md").read_text()


def test_an_eb_stage_recorded_before_train_on_eval_reads_as_the_papers_protocol():
    recorded = {"env.kind": "eb_habitat"}  # trained on the eval episodes: there was no other way then
    assert differences(recorded, {"env.kind": "eb_habitat", "env.train_on_eval": True}) == ""
    assert "env.train_on_eval: True -> False" in differences(recorded, {"env.kind": "eb_habitat",
                                                                        "env.train_on_eval": False})  # fmt: skip


# -- 3. All six subsets --------------------------------------------------------------------------------------------


def test_subsets_all_is_embodiedbenchs_six_with_the_papers_five_first(eb, tmp_path):
    cfg = eb_config(tmp_path, "habitat", "subsets=all")
    assert list(cfg.subsets) == list(ALL_SUBSETS) and set(ALL_SUBSETS) == set(EVAL_SETS)
    assert ALL_SUBSETS[:5] == tuple(eb_config(tmp_path, "habitat").subsets)  # the default's five, in order
    habitat_names = [eb_subset_name("eb_habitat", s) for s in ALL_SUBSETS]
    assert habitat_names[3] == "spatial_relationship"
    assert sorted(habitat_names) == sorted(fake.HABITAT_EVAL_SETS)
    assert [eb_subset_name("eb_alfred", s) for s in ALL_SUBSETS] == list(ALL_SUBSETS)  # ALFRED's "spatial"
    for bad, message in [("subsets=six", r"subsets='six' is not valid; choose all"),
                         ("subsets=[base,base]", "names a subset twice"),
                         ("subsets=[base,spatial_awareness]", r"'spatial_awareness', which env=eb_habitat")]:  # fmt: skip
        with pytest.raises(ConfigError, match=message):
            eb_config(tmp_path, "habitat", bad)


def test_subsets_all_on_babyai_eb_stops_at_start_up(tmp_path):
    with initialize_config_dir(config_dir=str(CONFIGS), version_base=None):
        cfg = compose(config_name="toy", overrides=[f"output_dir={tmp_path}", "subsets=all"])
    assert subset_names(cfg) == list(ALL_SUBSETS)
    with pytest.raises(ConfigError, match=r"'visual_appearance', which env=babyai_eb does not have.*=eb_"):
        train(cfg)
    assert not any(tmp_path.iterdir())  # nothing was written
