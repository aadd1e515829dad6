"""A test double of EmbodiedBench's ``EBAlfEnv`` and ``EBHabEnv`` (EmbodiedBench commit b247936).

It keeps what the adapters rely on and nothing of the simulators: the constructor signatures and ``ValidEvalSets``
asserts (ALFRED spells ``spatial``, Habitat ``spatial_relationship``; Habitat's default ``'train'`` fails); the
old-gym 4-tuple ``step`` and the info keys; ``episode_elapsed_seconds`` as each env returns it (ALFRED a float,
Habitat a 1-tuple, from a trailing comma in ``EBHabEnv.step``) and ``_episode_start_time``, which the evaluator
reads after a ``-1`` / ``-2`` plan; ALFRED's ``type(action) == int`` / ``str`` dispatch and its ``assert False``
on an unknown action string; Habitat's int-only ``language_skill_set[action]``; ALFRED's per-episode instance
actions appended on ``reset``; the 30-step and 10-invalid limits; ``_current_episode_num`` (ALFRED plays
``dataset[_current_episode_num]``; Habitat plays the habitat iterator's next episode unless ``current_episode``
was set, as ``habitat.Env`` does). Habitat's iterator orders episodes as habitat-lab v0.3.0's (and EmbodiedBench's
``CustomEpisodeIterator``) does with habitat's defaults, seeded with the composed config's ``habitat.seed`` (100):
``random.seed(100)``, ``random.shuffle`` of ``dataset.episodes`` in place, then a stable grouping by scene;
``habitat.Env`` takes the first episode at construction (``tests/fake_habitat.py``). The side effects are
EmbodiedBench's too: importing either env module imports ``embodiedbench.main``, which links ``data`` into the
working directory, and ``EBHabEnv.__init__`` clears Hydra's global state, then calls (the double of)
``habitat.get_config``, which registers habitat's Hydra search-path plugin and sets Hydra's version base.
ALFRED's episodes are the entries of its split file (``task``, ``repeat_idx``, ``instruction``), each played from
its trajectory file, as ``utils.load_task_json`` finds it; Habitat's ``train_validation.pickle`` (shipped beside the
subsets, not in ``ValidEvalSets``) holds ``HABITAT_TRAIN_TASKS``, every subset's pickle ``HABITAT_TASKS``.
``step_failures`` makes the next ``step`` calls raise, as a Unity or habitat-sim crash does (after the step
counter moved, as in EmbodiedBench).

A task is a goal sequence of action names: an action succeeds iff it is the next goal action or a ``find`` /
``navigate`` action; progress is the fraction of the goal done. ``install`` writes an importable ``embodiedbench`` package
whose env modules re-export these classes, and lays out the files the adapters check (X socket, ALFRED
trajectories, Habitat pickles and scene assets).
"""

from __future__ import annotations

import importlib
import json
import pickle
import sys
import time
from collections import defaultdict
from pathlib import Path
from types import SimpleNamespace

import numpy as np
from hydra.core.plugins import Plugins
from hydra.version import VersionBase

from tests import fake_habitat

ALFRED_EVAL_SETS = [
    "base",
    "common_sense",
    "complex_instruction",
    "spatial",
    "visual_appearance",
    "long_horizon",
]
HABITAT_EVAL_SETS = [
    "base", "common_sense", "complex_instruction", "spatial_relationship", "visual_appearance", "long_horizon",
]  # fmt: skip
ALFRED_GLOBAL_ACTIONS = [
    "find a Apple", "find a Fridge", "find a Cabinet", "pick up the Apple", "put down the object in hand",
    "drop the object in hand", "open the Fridge", "close the Fridge", "open the Cabinet", "close the Cabinet",
]  # fmt: skip
# Per episode of every subset of splits.json: instruction, goal sequence, and the scene's extra instances (ALFRED
# appends actions for them). Episode i is a trajectory of its own, ALFRED_TRAJECTORIES[i], with one annotation.
ALFRED_TASKS = [
    ("Put an apple in the fridge.", ["find a Apple", "pick up the Apple", "find a Fridge", "open the Fridge",
                                     "put down the object in hand"], ["Cabinet_2"]),
    ("Put an apple in the third cabinet.", ["find a Apple", "pick up the Apple", "find a Cabinet_3",
                                            "open the Cabinet_3", "put down the object in hand"],
     ["Cabinet_2", "Cabinet_3"]),
    ("Pick up an apple.", ["find a Apple", "pick up the Apple"], []),
]  # fmt: skip
ALFRED_TRAJECTORIES = [
    "pick_and_place_simple-Apple-None-Fridge-1/trial_T20190001_000001_000001",
    "pick_and_place_simple-Apple-None-Cabinet-2/trial_T20190002_000002_000002",
    "pick_and_place_simple-Apple-None-None-3/trial_T20190003_000003_000003",
]
# ALFRED trajectories under json_2.1.0 that no subset of splits.json plays (EmbodiedBench's folder holds 240 such at
# b247936): per trajectory, its annotations' task_desc (one ann_<k>.json each), the goal and the extra instances.
ALFRED_TRAIN_TASKS = {
    "pick_and_place_simple-Apple-None-Cabinet-5/trial_T20190005_000005_000005": (
        ["Put an apple in a cabinet.", "Store the apple in the cabinet."],
        ["find a Apple", "pick up the Apple", "find a Cabinet", "open the Cabinet", "put down the object in hand"],
        [],
    ),
    "look_at_obj-None-None-Fridge-4/trial_T20190004_000004_000004": (
        ["Open the fridge.", "Open the refrigerator door."], ["find a Fridge", "open the Fridge"], ["Cabinet_2"],
    ),
}  # fmt: skip
HABITAT_ACTIONS = [
    "navigate to the sofa", "navigate to the table 1", "navigate to the refrigerator", "pick up the apple",
    "pick up the bowl", "place at the sofa", "place at the table 1", "open the refrigerator",
]  # fmt: skip
# Per episode of the dataset file: instruction, goal sequence, scene.
HABITAT_TASKS = [
    ("Move the apple to the sofa.", ["navigate to the table 1", "pick up the apple", "navigate to the sofa",
                                     "place at the sofa"], "apt_0"),
    ("Bring a bowl to table 1.", ["navigate to the sofa", "pick up the bowl", "navigate to the table 1",
                                  "place at the table 1"], "apt_1"),
    ("Pick up the apple.", ["navigate to the table 1", "pick up the apple"], "apt_0"),
    ("Open the refrigerator.", ["navigate to the refrigerator", "open the refrigerator"], "apt_2"),
    ("Pick up the bowl.", ["navigate to the sofa", "pick up the bowl"], "apt_1"),
    ("Put the apple on table 1.", ["navigate to the sofa", "pick up the apple", "navigate to the table 1",
                                   "place at the table 1"], "apt_2"),
]  # fmt: skip
# EB-Habitat's train split (datasets/train_validation.pickle, not in ValidEvalSets): instruction, goal, scene.
HABITAT_TRAIN_TASKS = [
    ("Move the bowl to the sofa.", ["navigate to the table 1", "pick up the bowl", "navigate to the sofa",
                                    "place at the sofa"], "apt_3"),
    ("Pick up the bowl on table 1.", ["navigate to the table 1", "pick up the bowl"], "apt_3"),
    ("Open the fridge.", ["navigate to the refrigerator", "open the refrigerator"], "apt_4"),
]  # fmt: skip
HABITAT_CONFIG_PATH = ""  # EBHabEnv's config/task/language_rearrangement.yaml; set by `install`
ALFRED_SPLIT_PATH = ""  # EBAlfEnv's data/splits/splits.json; set by `install`
ALFRED_DATASET_PATH = ""  # EBAlfEnv's data/json_2.1.0; set by `install`
ALFRED_PREFIXES = (
    "find ",
    "pick up ",
    "put down ",
    "open ",
    "close ",
    "turn on ",
    "turn off ",
    "slice ",
    "drop",
)


def frame(resolution: int, episode: int, step: int) -> np.ndarray:
    """The fake camera image: every pixel is ``(10 * step + episode) % 256``."""
    return np.full((resolution, resolution, 3), (10 * step + episode) % 256, dtype=np.uint8)


class _Task:
    def __init__(self, goal: list[str]) -> None:
        self.goal, self.done = goal, 0

    def execute(self, name: str) -> bool:
        if self.done < len(self.goal) and name == self.goal[self.done]:
            self.done += 1
            return True
        return name.startswith(("find ", "navigate "))

    @property
    def progress(self) -> float:
        return self.done / len(self.goal)


def load_task_json(task: dict) -> dict:
    """``embodiedbench.envs.eb_alfred.utils.load_task_json``: ``json_2.1.0/<task>/pp/ann_<repeat_idx>.json``."""
    with open(Path(ALFRED_DATASET_PATH, task["task"], "pp", f"ann_{task['repeat_idx']}.json")) as f:
        return json.load(f)


class EBAlfEnv:
    """``embodiedbench.envs.eb_alfred.EBAlfEnv.EBAlfEnv``: the split file's entries (``task``, ``repeat_idx``,
    ``instruction``), each played from its trajectory file."""

    def __init__(self, eval_set="base", exp_name="", down_sample_ratio=1.0, selected_indexes=(), detection_box=False,
                 resolution=500):  # fmt: skip
        assert eval_set in ALFRED_EVAL_SETS
        self.eval_set, self.resolution, self.selected_indexes = eval_set, resolution, selected_indexes
        with open(ALFRED_SPLIT_PATH) as f:  # _load_dataset (down_sample_ratio 1)
            self.dataset = json.load(f)[eval_set]
        if len(selected_indexes):
            self.dataset = [self.dataset[i] for i in selected_indexes]
        self.number_of_episodes = len(self.dataset)
        self._reset = False
        self._current_episode_num = 0
        self._current_step = 0
        self._max_episode_steps = 30
        self._cur_invalid_actions = 0
        self._max_invalid_actions = 10
        self._episode_start_time = 0  # as EmbodiedBench's __init__; reset() sets it
        self.episode_language_instruction = ""
        self.language_skill_set = list(ALFRED_GLOBAL_ACTIONS)
        self.step_calls: list = []  # what the adapter handed to step()
        self.step_failures = 0  # the next step() calls that raise
        self.closed = False

    def reset(self):
        assert self._current_episode_num < self.number_of_episodes
        task = self.dataset[self._current_episode_num]
        traj = load_task_json(task)  # _reset_controller: the trajectory, with the entry's own instruction
        self._episode, goal, instances = traj["fake_id"], traj["fake_goal"], traj["fake_instances"]
        self.episode_language_instruction = task["instruction"]
        self.language_skill_set = list(ALFRED_GLOBAL_ACTIONS)
        for obj in instances:  # generate_additional_action_space()
            self.language_skill_set += [f"find a {obj}", f"open the {obj}", f"close the {obj}"]
        self._task = _Task(goal)
        self._current_step = 0
        self._cur_invalid_actions = 0
        self._current_episode_num += 1
        self._reset = True
        self._episode_start_time = time.time()
        return {"head_rgb": frame(self.resolution, self._episode, 0)}

    def step(self, action, reasoning=""):
        assert self._reset, "Reset env before stepping"
        self.step_calls.append(action)
        self._current_step += 1
        if self.step_failures:
            self.step_failures -= 1
            raise TimeoutError("Unity did not answer")
        if type(action) == int:  # noqa: E721 (EBAlfEnv's own dispatch)
            lang_action = self.language_skill_set[action]
        elif type(action) == str:  # noqa: E721
            lang_action = action
        else:
            raise NotImplementedError
        assert lang_action.startswith(ALFRED_PREFIXES), "ThorConnector.llm_skill_interact: unknown action"
        before = self._task.done
        success = self._task.execute(lang_action)
        if not success:
            self._cur_invalid_actions += 1
        reward, done = float(self._task.done - before), False
        info = {
            "task_success": float(self._task.done == len(self._task.goal)),
            "task_progress": self._task.progress,
        }
        if (
            self._current_step >= self._max_episode_steps
            or info["task_success"]
            or (self._cur_invalid_actions >= self._max_invalid_actions)
        ):
            done = True
        info.update(
            instruction=self.episode_language_instruction,
            env_step=self._current_step,
            env_feedback="Last action executed successfully."
            if success
            else "Last action is invalid. Not possible.",
            episode_elapsed_seconds=time.time() - self._episode_start_time,
            last_action_success=float(success),
            object_states={
                "cooled_objects": [],
                "heated_objects": [],
                "cleaned_objects": [],
                "visible_objs": [],
            },
            action_id=action,
            action_description=self.language_skill_set[action] if type(action) == int else action,  # noqa: E721
            reasoning=reasoning,
        )
        return {"head_rgb": frame(self.resolution, self._episode, self._current_step)}, reward, done, info

    def close(self):
        self.closed = True


class _GymEnv:
    """``habitat.gym.make_gym_from_config(...)``; ``env.env._env`` is the ``habitat.Env``, as in EBHabEnv."""

    def __init__(self, episodes: list, seed: int, tasks: list) -> None:
        self.env = SimpleNamespace(env=SimpleNamespace(_env=fake_habitat.HabitatEnv(episodes, seed)))
        self.number_of_episodes = len(episodes)
        self.tasks = tasks

    def reset(self, return_info=False):
        self.episode = self.env.env._env.reset().task
        obs = {"head_rgb": frame(self.resolution, self.episode, 0), "debug_info": None}
        return (obs, {"lang_goal": self.tasks[self.episode][0]}) if return_info else obs


class EBHabEnv:
    """``embodiedbench.envs.eb_habitat.EBHabEnv.EBHabEnv``."""

    instances = 0  # constructions, to check that seeking an episode does not rebuild the simulator

    def __init__(self, eval_set="train", exp_name="", down_sample_ratio=1.0, start_epi_index=0, resolution=500,
                 recording=True):  # fmt: skip
        from hydra.core.global_hydra import GlobalHydra

        GlobalHydra.instance().clear()  # EBHabEnv's first line
        self.config = fake_habitat.get_config(HABITAT_CONFIG_PATH)
        assert eval_set in HABITAT_EVAL_SETS  # the list the EBHabEnv module exports as ValidEvalSets
        type(self).instances += 1
        self.eval_set, self.resolution, self.recording = eval_set, resolution, recording
        # datasets/<eval_set>.pickle: every subset's holds HABITAT_TASKS, train_validation's HABITAT_TRAIN_TASKS.
        self.tasks = HABITAT_TRAIN_TASKS if eval_set == "train_validation" else HABITAT_TASKS
        episodes = [SimpleNamespace(episode_id=str(i), scene_id=scene, task=i)
                    for i, (_, _, scene) in enumerate(self.tasks)]  # fmt: skip
        self.dataset = SimpleNamespace(episodes=episodes)
        self.env = _GymEnv(episodes, self.config.habitat.seed, self.tasks)
        self.env.resolution = resolution
        self.number_of_episodes = self.env.number_of_episodes * down_sample_ratio
        self._reset = False
        self._current_episode_num = 0
        while start_epi_index >= 1 and self._current_episode_num < start_epi_index:
            self.env.reset(return_info=False)
            self._current_episode_num += 1
        self._current_step = 0
        self._max_episode_steps = 30
        self._cur_invalid_actions = 0
        self._max_invalid_actions = 10
        self._episode_start_time = 0  # as EmbodiedBench's __init__; reset() sets it
        self.episode_language_instruction = ""
        self.language_skill_set = list(HABITAT_ACTIONS)
        self.played: list[int] = []  # the dataset index of every episode habitat played
        self.step_calls: list = []
        self.step_failures = 0
        self.closed = False

    def reset(self, **kwargs):
        assert self._current_episode_num <= self.number_of_episodes
        obs, info = self.env.reset(return_info=True)
        self.episode_language_instruction = info["lang_goal"]
        self.episode_data = self.dataset.episodes[self._current_episode_num]
        self.played.append(self.env.episode)
        self._task = _Task(self.tasks[self.env.episode][1])
        self._current_step = 0
        self._cur_invalid_actions = 0
        self._current_episode_num += 1
        self._reset = True
        self._episode_start_time = time.time()
        return obs

    def step(self, action, reasoning="", **kwargs):
        assert self._reset, "Reset env before stepping"
        self.step_calls.append(action)
        self._current_step += 1
        if self.step_failures:
            self.step_failures -= 1
            raise RuntimeError("habitat-sim: EGL context lost")
        name = self.language_skill_set[action]  # a str raises TypeError, as in EBHabEnv
        before = self._task.done
        invalid = not self._task.execute(name)
        success = self._task.done == len(self._task.goal)
        info = {
            "was_prev_action_invalid": invalid, "predicate_task_success": success,
            "task_progress": self._task.progress, "subgoal_reward": float(self._task.done - before) * 5.0,
            "num_steps": self._current_step, "lang_goal": self.episode_language_instruction, "action": name,
        }  # fmt: skip
        reward, done = info["subgoal_reward"] - 0.05 * invalid, success or self._current_step >= 30
        if invalid:
            self._cur_invalid_actions += 1
        if (
            self._current_step >= self._max_episode_steps
            or self._cur_invalid_actions >= self._max_invalid_actions
        ):
            done = True
        info["env_feedback"] = "Last action is invalid." if invalid else "Last action executed successfully."
        info["env_step"] = self._current_step
        info["episode_elapsed_seconds"] = (time.time() - self._episode_start_time,)  # EBHabEnv's 1-tuple
        info["action_id"] = action
        info["action_description"] = self.language_skill_set[action]
        info["reasoning"] = reasoning
        info["instruction"] = self.episode_language_instruction
        info["last_action_success"] = 1 - float(invalid)
        info["task_success"] = success
        if info["task_success"]:
            info["task_progress"] = 1.0
        obs = {"head_rgb": frame(self.resolution, self.env.episode, self._current_step), "debug_info": None}
        return obs, reward, done, info

    def close(self):
        self.closed = True


# The modules `install` writes, and what each holds.
PACKAGE_FILES = {
    "__init__.py": "",
    "main.py": (
        '"""Double of embodiedbench.main: on import it links <package>/envs/eb_habitat/data as ./data, as EB\'s does."""\n'
        "import os\n\n"
        "if not os.path.lexists('data'):\n"
        "    os.symlink(os.path.join(os.path.dirname(__file__), 'envs', 'eb_habitat', 'data'), 'data')\n"
    ),
    "envs/__init__.py": "",
    "envs/eb_alfred/__init__.py": "",
    "envs/eb_habitat/__init__.py": "",
    "envs/eb_alfred/EBAlfEnv.py": (
        "import os\n\n"
        "import embodiedbench.main  # noqa: F401 (EBAlfEnv imports its logger from there)\n"
        "from tests.fake_embodiedbench import ALFRED_EVAL_SETS as ValidEvalSets, EBAlfEnv  # noqa: F401\n\n"
        "X_DISPLAY = '1'\n"
        "ALFRED_SPLIT_PATH = os.path.join(os.path.dirname(__file__), 'data/splits/splits.json')\n"
        "ALFRED_DATASET_PATH = os.path.join(os.path.dirname(__file__), 'data/json_2.1.0')\n"
    ),
    "envs/eb_habitat/EBHabEnv.py": (
        "import embodiedbench.main  # noqa: F401 (EBHabEnv imports its logger from there)\n"
        "from tests.fake_embodiedbench import HABITAT_EVAL_SETS as ValidEvalSets, EBHabEnv  # noqa: F401\n"
    ),
}


def install(monkeypatch, root: Path) -> SimpleNamespace:
    """Write the fake ``embodiedbench`` package under ``root``, put it first on ``sys.path``, lay out the files
    the adapters check; ``sys.modules`` forgets every ``embodiedbench`` module after the test.

    ``root`` gets ``embodiedbench/envs/eb_alfred/data/splits/splits.json`` (every subset: ``ALFRED_TASKS``),
    ``embodiedbench/envs/eb_alfred/data/json_2.1.0/<task>/pp/ann_<k>.json`` (those trajectories and
    ``ALFRED_TRAIN_TASKS``), ``embodiedbench/envs/eb_habitat/datasets/<subset>.pickle`` and
    ``train_validation.pickle``, ``embodiedbench/envs/eb_habitat/data/replica_cad/``, EmbodiedBench's task yaml under
    ``embodiedbench/envs/eb_habitat/config/task/``, habitat's config folder ``habitat/config/`` and
    ``tmp/.X11-unix/X1`` (pass ``root / "tmp"`` as the adapter's ``X_TMP_DIR``).
    """
    source = root / "embodiedbench"
    for name, text in PACKAGE_FILES.items():
        (source / name).parent.mkdir(parents=True, exist_ok=True)
        (source / name).write_text(text)
    package = source / "envs"
    alfred_data = package / "eb_alfred" / "data"
    eval_entries = [{"task": ALFRED_TRAJECTORIES[i], "repeat_idx": 0, "instruction": instruction}
                    for i, (instruction, _, _) in enumerate(ALFRED_TASKS)]  # fmt: skip
    (alfred_data / "splits").mkdir(parents=True)
    splits = {subset: eval_entries for subset in ALFRED_EVAL_SETS}
    (alfred_data / "splits" / "splits.json").write_text(json.dumps(splits))
    trajectories = {task: ([instruction], goal, instances) for task, (instruction, goal, instances)
                    in zip(ALFRED_TRAJECTORIES, ALFRED_TASKS, strict=True)}  # fmt: skip
    trajectories.update(ALFRED_TRAIN_TASKS)
    for fake_id, (task, (descs, goal, instances)) in enumerate(trajectories.items()):
        traj = {"turk_annotations": {"anns": [{"task_desc": d} for d in descs]}, "fake_id": fake_id,
                "fake_goal": goal, "fake_instances": instances}  # fmt: skip
        for k in range(len(descs)):
            path = alfred_data / "json_2.1.0" / task / "pp" / f"ann_{k}.json"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(traj))
    monkeypatch.setattr(f"{__name__}.ALFRED_SPLIT_PATH", str(alfred_data / "splits" / "splits.json"))
    monkeypatch.setattr(f"{__name__}.ALFRED_DATASET_PATH", str(alfred_data / "json_2.1.0"))
    (package / "eb_habitat" / "datasets").mkdir(parents=True)
    for subset in [*HABITAT_EVAL_SETS, "train_validation"]:
        (package / "eb_habitat" / "datasets" / f"{subset}.pickle").write_bytes(pickle.dumps({"episodes": []}))
    (package / "eb_habitat" / "data" / "replica_cad").mkdir(parents=True)
    task_yaml = package / "eb_habitat" / "config" / "task" / "language_rearrangement.yaml"
    fake_habitat.write_configs(monkeypatch, root / "habitat" / "config", task_yaml)
    monkeypatch.setattr(f"{__name__}.HABITAT_CONFIG_PATH", str(task_yaml))
    # A double built outside an adapter registers habitat's plugin and sets the version base for good, as habitat
    # does: the test's end puts Hydra's registry and version base back, so no other test sees them.
    plugins = Plugins.instance()
    subclasses = {kind: list(classes) for kind, classes in plugins.plugin_type_to_subclass_list.items()}
    monkeypatch.setattr(plugins, "plugin_type_to_subclass_list", defaultdict(list, subclasses))
    monkeypatch.setattr(plugins, "class_name_to_class", dict(plugins.class_name_to_class))
    monkeypatch.setattr(VersionBase.instance(), "version_base", VersionBase.instance().getbase())
    (root / "tmp" / ".X11-unix").mkdir(parents=True)
    (root / "tmp" / ".X11-unix" / "X1").touch()
    for name in [m for m in sys.modules if m.split(".")[0] == "embodiedbench"]:
        monkeypatch.delitem(sys.modules, name)
    modules = ["embodiedbench", "embodiedbench.main", "embodiedbench.envs", "embodiedbench.envs.eb_alfred",
               "embodiedbench.envs.eb_habitat", "embodiedbench.envs.eb_alfred.EBAlfEnv",
               "embodiedbench.envs.eb_habitat.EBHabEnv"]  # fmt: skip
    for name in modules:  # recorded as absent, so monkeypatch removes what the test imports
        monkeypatch.setitem(sys.modules, name, None)
        del sys.modules[name]
    monkeypatch.syspath_prepend(str(root))
    importlib.invalidate_caches()
    EBHabEnv.instances = 0
    return SimpleNamespace(package=package, x_tmp_dir=root / "tmp")


def install_here(monkeypatch, tmp_path: Path) -> SimpleNamespace:
    """:func:`install` under ``tmp_path``, the adapters' X socket directory pointed into it, and ``tmp_path`` as the
    working directory (EmbodiedBench's envs write relative to it): what an EB test needs before building an env."""
    from memctrl.envs import embodiedbench

    installed = install(monkeypatch, tmp_path)
    monkeypatch.setattr(embodiedbench, "X_TMP_DIR", str(installed.x_tmp_dir))
    monkeypatch.chdir(tmp_path)
    return installed

