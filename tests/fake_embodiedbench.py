"""A test double of EmbodiedBench's ``EBAlfEnv`` and ``EBHabEnv`` (EmbodiedBench commit b247936).

It keeps what the adapters rely on and nothing of the simulators: the constructor signatures and ``ValidEvalSets``
asserts (ALFRED spells ``spatial``, Habitat ``spatial_relationship``; Habitat's default ``'train'`` fails); the
old-gym 4-tuple ``step`` and the info keys, Habitat's 1-tuple ``episode_elapsed_seconds`` included; ALFRED's
``type(action) == int`` / ``str`` dispatch and its ``assert False`` on an unknown action string; Habitat's
int-only ``language_skill_set[action]``; ALFRED's per-episode instance actions appended on ``reset``; the 30-step
and 10-invalid limits; ``_current_episode_num`` (ALFRED plays ``dataset[_current_episode_num]``; Habitat plays the
habitat iterator's next episode unless ``current_episode`` was set, as ``habitat.Env`` does).

A task is a goal sequence of action names: an action succeeds iff it is the next goal action or a ``find`` /
``navigate`` action; progress is the fraction of the goal done. ``install`` puts both modules in ``sys.modules``
and lays out the files the adapters check (X socket, ALFRED trajectories, Habitat pickles and scene assets).
"""

from __future__ import annotations

import pickle
import sys
import time
import types
from pathlib import Path
from types import SimpleNamespace

import numpy as np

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
# Per episode: instruction, goal sequence, and the scene's extra instances (ALFRED appends actions for them).
ALFRED_TASKS = [
    ("Put an apple in the fridge.", ["find a Apple", "pick up the Apple", "find a Fridge", "open the Fridge",
                                     "put down the object in hand"], ["Cabinet_2"]),
    ("Put an apple in the third cabinet.", ["find a Apple", "pick up the Apple", "find a Cabinet_3",
                                            "open the Cabinet_3", "put down the object in hand"],
     ["Cabinet_2", "Cabinet_3"]),
    ("Pick up an apple.", ["find a Apple", "pick up the Apple"], []),
]  # fmt: skip
HABITAT_ACTIONS = [
    "navigate to the sofa", "navigate to the table 1", "navigate to the refrigerator", "pick up the apple",
    "pick up the bowl", "place at the sofa", "place at the table 1", "open the refrigerator",
]  # fmt: skip
HABITAT_TASKS = [
    ("Move the apple to the sofa.", ["navigate to the table 1", "pick up the apple", "navigate to the sofa",
                                     "place at the sofa"]),
    ("Bring a bowl to table 1.", ["navigate to the sofa", "pick up the bowl", "navigate to the table 1",
                                  "place at the table 1"]),
    ("Pick up the apple.", ["navigate to the table 1", "pick up the apple"]),
    ("Open the refrigerator.", ["navigate to the refrigerator", "open the refrigerator"]),
]  # fmt: skip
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


class EBAlfEnv:
    """``embodiedbench.envs.eb_alfred.EBAlfEnv.EBAlfEnv``."""

    def __init__(self, eval_set="base", exp_name="", down_sample_ratio=1.0, selected_indexes=(), detection_box=False,
                 resolution=500):  # fmt: skip
        assert eval_set in ALFRED_EVAL_SETS
        self.eval_set, self.resolution, self.selected_indexes = eval_set, resolution, selected_indexes
        self.dataset = list(range(len(ALFRED_TASKS)))
        if len(selected_indexes):
            self.dataset = [self.dataset[i] for i in selected_indexes]
        self.number_of_episodes = len(self.dataset)
        self._reset = False
        self._current_episode_num = 0
        self._current_step = 0
        self._max_episode_steps = 30
        self._cur_invalid_actions = 0
        self._max_invalid_actions = 10
        self.episode_language_instruction = ""
        self.language_skill_set = list(ALFRED_GLOBAL_ACTIONS)
        self.step_calls: list = []  # what the adapter handed to step()
        self.closed = False

    def reset(self):
        assert self._current_episode_num < self.number_of_episodes
        self._episode = self.dataset[self._current_episode_num]
        instruction, goal, instances = ALFRED_TASKS[self._episode]
        self.episode_language_instruction = instruction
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


class _HabitatEnv:
    """``habitat.Env``'s episode API: ``episodes``, the ``current_episode`` setter, ``reset``."""

    def __init__(self, episodes: list) -> None:
        self.episodes = episodes
        self._iterator = iter(episodes)
        self._forced = None

    @property
    def current_episode(self):
        return self._current

    @current_episode.setter
    def current_episode(self, episode) -> None:
        self._forced = episode  # habitat: `_episode_from_iter_on_reset = False`

    def reset(self):
        self._current = self._forced if self._forced is not None else next(self._iterator)
        self._forced = None
        return self._current


class _GymEnv:
    """``habitat.gym.make_gym_from_config(...)``; ``env.env._env`` is the ``habitat.Env``, as in EBHabEnv."""

    def __init__(self, episodes: list) -> None:
        self.env = SimpleNamespace(env=SimpleNamespace(_env=_HabitatEnv(episodes)))
        self.number_of_episodes = len(episodes)

    def reset(self, return_info=False):
        episode = self.env.env._env.reset()
        self.episode = episode
        obs = {"head_rgb": frame(self.resolution, episode, 0), "debug_info": None}
        return (obs, {"lang_goal": HABITAT_TASKS[episode][0]}) if return_info else obs


class EBHabEnv:
    """``embodiedbench.envs.eb_habitat.EBHabEnv.EBHabEnv``."""

    instances = 0  # constructions, to check that seeking an episode does not rebuild the simulator

    def __init__(self, eval_set="train", exp_name="", down_sample_ratio=1.0, start_epi_index=0, resolution=500,
                 recording=True):  # fmt: skip
        assert eval_set in HABITAT_EVAL_SETS
        type(self).instances += 1
        self.eval_set, self.resolution, self.recording = eval_set, resolution, recording
        episodes = list(range(len(HABITAT_TASKS)))
        self.dataset = SimpleNamespace(episodes=episodes)
        self.env = _GymEnv(episodes)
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
        self.episode_language_instruction = ""
        self.language_skill_set = list(HABITAT_ACTIONS)
        self.played: list[tuple[int, int]] = []  # (episode_data index, episode habitat played)
        self.step_calls: list = []
        self.closed = False

    def reset(self, **kwargs):
        assert self._current_episode_num <= self.number_of_episodes
        obs, info = self.env.reset(return_info=True)
        self.episode_language_instruction = info["lang_goal"]
        self.episode_data = self.dataset.episodes[self._current_episode_num]
        self.played.append((self.episode_data, self.env.episode))
        self._task = _Task(HABITAT_TASKS[self.env.episode][1])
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


def install(monkeypatch, root: Path) -> SimpleNamespace:
    """Put the fake ``embodiedbench`` modules in ``sys.modules`` and lay out the files the adapters check.

    ``root`` gets ``embodiedbench/envs/eb_alfred/data/json_2.1.0/``, ``embodiedbench/envs/eb_habitat/datasets/
    <subset>.pickle``, ``tmp/.X11-unix/X1`` (pass ``root / "tmp"`` as the adapter's ``X_TMP_DIR``) and
    ``data/replica_cad/`` (chdir to ``root`` for Habitat's scene assets).
    """
    package = root / "embodiedbench" / "envs"
    (package / "eb_alfred" / "data" / "json_2.1.0").mkdir(parents=True)
    (package / "eb_habitat" / "datasets").mkdir(parents=True)
    for subset in HABITAT_EVAL_SETS:
        (package / "eb_habitat" / "datasets" / f"{subset}.pickle").write_bytes(pickle.dumps({"episodes": []}))
    (root / "tmp" / ".X11-unix").mkdir(parents=True)
    (root / "tmp" / ".X11-unix" / "X1").touch()
    (root / "data" / "replica_cad").mkdir(parents=True)

    def module(name: str, file: Path | None = None, **attrs) -> types.ModuleType:
        mod = types.ModuleType(name)
        mod.__file__ = str(file) if file else None
        mod.__dict__.update(attrs)
        monkeypatch.setitem(sys.modules, name, mod)
        return mod

    module("embodiedbench")
    module("embodiedbench.envs")
    module("embodiedbench.envs.eb_alfred")
    module("embodiedbench.envs.eb_habitat")
    alfred = module(
        "embodiedbench.envs.eb_alfred.EBAlfEnv", package / "eb_alfred" / "EBAlfEnv.py",
        EBAlfEnv=EBAlfEnv, ValidEvalSets=ALFRED_EVAL_SETS, X_DISPLAY="1",
    )  # fmt: skip
    habitat = module(
        "embodiedbench.envs.eb_habitat.EBHabEnv", package / "eb_habitat" / "EBHabEnv.py",
        EBHabEnv=EBHabEnv, ValidEvalSets=HABITAT_EVAL_SETS,
    )  # fmt: skip
    EBHabEnv.instances = 0
    return SimpleNamespace(alfred=alfred, habitat=habitat, package=package, x_tmp_dir=root / "tmp")
