"""EmbodiedBench's EB-ALFRED and EB-Habitat behind the embodied-env interface the MemCtrl pipeline uses.

``EBAlfredAdapter`` wraps ``embodiedbench.envs.eb_alfred.EBAlfEnv.EBAlfEnv`` and ``EBHabitatAdapter`` wraps
``embodiedbench.envs.eb_habitat.EBHabEnv.EBHabEnv`` (EmbodiedBench commit ``b247936``; the 2026 versions keep
the same reset/step/info contract). ``make_embodiedbench_env(kind, ...)`` picks one. EmbodiedBench is imported
only when an adapter is built, so MemCtrl installs and tests without it.

The interface, shared with ``BabyAIEBEnv``: ``reset(episode_index=None) -> obs`` and ``step(action, reasoning="",
context=None) -> (obs, reward, done, info)``; attributes ``language_skill_set``, ``episode_language_instruction``,
``number_of_episodes``, ``current_episode_index``, ``last_observation``. ``obs`` holds ``head_rgb`` (uint8,
H×W×3), ``description`` (always ``""``), ``env_step``, ``eval_set`` (EmbodiedBench's subset name, which picks its
prompt's examples), ``objects = []`` and ``carrying = None``. ``reasoning`` is the planner's raw response, as in
EmbodiedBench; ``context`` is ignored (EmbodiedBench has no memory rule).

* **One agent step is one planner call and one env step**: the pipeline executes the plan's first action and
  replans, because the gate decides per observation (EmbodiedBench's evaluator runs a plan open-loop).
* **Plans without an action** (the pipeline hands over ``""``) are told apart by the raw response
  (:func:`classify_unplayable`): an empty plan (EmbodiedBench's ``-2``) ends the episode, ``action_id == -2``, no
  reward and no invalid action (``empty_plan="invalid"`` makes it a ``-1`` instead); any other (``-1``) spends one
  of the 10 invalid actions, reward ``-1``, no env step, with ``info["output_format_error"]`` when EmbodiedBench
  would count it in ``planner_output_error``.
* **Simulator failures**: a ``reset`` or ``step`` that raises is retried ``step_retries`` times, ``retry_delay_s``
  apart (EmbodiedBench retries forever, 30 s apart); a step that still fails ends the episode with
  ``info["simulator_error"]``, a reset that still fails raises ``EmbodiedBenchSimulatorError``.
* **Episodes**: ``reset(i)`` plays EmbodiedBench's episode ``i``: ALFRED's split file in order (``selected_indexes``
  picks from it), Habitat's in the shuffled, scene-grouped order of habitat's episode iterator (seed 100), read
  once before any reset. ``info["eb_episode"]`` is EmbodiedBench's number for the episode's result file. ALFRED
  rebuilds its action list on every reset; Habitat's takes integer ids only (names are mapped to ids here).
* **Splits**: ``split="eval"`` plays the subset's episodes. ``split="train"`` plays episodes no subset holds, the
  same for every subset (``eval_set`` still picks the prompt): EB-Habitat's ``datasets/train_validation.pickle``,
  which EmbodiedBench ships beside the subsets, and on EB-ALFRED every annotation of the ALFRED trajectories in
  EmbodiedBench's ``data/json_2.1.0`` that no subset of its split file plays (:func:`alfred_train_episodes`).
  EB-ALFRED's ``down_sample_ratio`` and ``selected_indexes`` select eval episodes only (EB-Habitat's
  ``down_sample_ratio`` cuts whichever pickle it plays).
* **Elapsed time**: ``info["episode_elapsed_seconds"]`` is a float; ``info["eb_episode_elapsed_seconds"]`` is what
  EmbodiedBench's result file holds if the episode ends at that step: ``[seconds]`` after an EB-Habitat env step
  (``EBHabEnv`` returns a 1-tuple, which ``json.dump`` writes as a list), a float after an EB-ALFRED env step and
  after any step that took no env step (the evaluator's ``time.time() - env._episode_start_time``).
* **Setup** (``memctrl.envs.embodiedbench_setup``): a missing install, X server or dataset raises
  ``EmbodiedBenchSetupError`` naming the fix; importing and building EmbodiedBench leaves no ``data`` link in the
  working directory, and Hydra's global state, plugin registry and version base as they were.

Neither simulator was run while writing this module; it is tested against a double of EmbodiedBench's contract
(``tests/fake_embodiedbench.py``). docs/embodiedbench.md lists what matches EmbodiedBench (each with the file it
was checked against) and what differs on purpose. Result files: ``memctrl.envs.eb_results``.

Examples:
    >>> env = make_embodiedbench_env("eb_habitat", eval_set="spatial")  # doctest: +SKIP
    >>> obs = env.reset(episode_index=3)  # doctest: +SKIP
    >>> obs, reward, done, info = env.step("navigate to the sofa")  # doctest: +SKIP
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal

from memctrl.envs.embodiedbench_base import (
    EMPTY_PLAN_ID,
    EVAL_SETS,
    INVALID_PLAN_ID,
    MAX_EPISODE_STEPS,
    MAX_INVALID_ACTIONS,
    SPLITS,
    EmbodiedBenchEnv,
    classify_unplayable,
)
from memctrl.envs.embodiedbench_setup import (
    ALFRED_INSTALL_STEP,
    HABITAT_INSTALL_STEP,
    EmbodiedBenchSetupError,
    EmbodiedBenchSimulatorError,
    check_alfred_setup,
    check_habitat_setup,
    working_directory,
)

__all__ = [
    "EMPTY_PLAN_ID", "EVAL_SETS", "INVALID_PLAN_ID", "MAX_EPISODE_STEPS", "MAX_INVALID_ACTIONS", "SPLITS",
    "EBAlfredAdapter", "EBHabitatAdapter", "EmbodiedBenchEnv", "EmbodiedBenchSetupError",
    "EmbodiedBenchSimulatorError", "alfred_train_episodes", "classify_unplayable", "eb_subset_name",
    "make_embodiedbench_env",
]  # fmt: skip

EB_KINDS = ("eb_alfred", "eb_habitat")
X_TMP_DIR = "/tmp"  # an X server on display :N leaves .X11-unix/XN (its socket) and .XN-lock here
HABITAT_TRAIN_SET = "train_validation"  # datasets/train_validation.pickle, outside EBHabEnv's ValidEvalSets


def alfred_train_episodes(split_file: Path, trajectories: Path) -> list[dict[str, Any]]:
    """EB-ALFRED's training episodes: every annotation (``<task>/pp/ann_<k>.json``) of the ALFRED trajectories
    under ``trajectories`` that no subset of ``split_file`` plays, as split-file entries (``task``, ``repeat_idx``;
    the ``instruction`` is read when the episode is played), sorted by trajectory, then annotation.

    At ``b247936`` that is 829 annotations of 240 trajectories (234 from ALFRED's own train split, 6 from its
    valid_seen), against the 130 valid_seen trajectories the six subsets play; the floor plans overlap, as
    ALFRED's seen splits do.
    """
    held_out = {entry["task"] for entries in json.loads(split_file.read_text()).values() for entry in entries}
    episodes = []
    for annotation in trajectories.glob("*/*/pp/ann_*.json"):
        task = annotation.parent.parent.relative_to(trajectories).as_posix()
        if task not in held_out:
            episodes.append({"task": task, "repeat_idx": int(annotation.stem.removeprefix("ann_"))})
    if not episodes:
        raise EmbodiedBenchSetupError(
            f"no ALFRED trajectory under {trajectories} lies outside the eval subsets of {split_file}, so EB-ALFRED "
            f"has no training episodes: set env.train_on_eval=true to train on the eval episodes (the paper's "
            f"protocol)"
        )
    return sorted(episodes, key=lambda entry: (entry["task"], entry["repeat_idx"]))


@contextlib.contextmanager
def _accepting(valid_eval_sets: list[str], name: str) -> Iterator[None]:
    """``EBHabEnv`` asserts ``eval_set in ValidEvalSets`` (its module's list): accept ``name`` while it is built."""
    valid_eval_sets.append(name)
    try:
        yield
    finally:
        valid_eval_sets.remove(name)


class EBAlfredAdapter(EmbodiedBenchEnv):
    """EB-ALFRED (AI2-THOR 2.1.0). Options: ``down_sample_ratio``, ``selected_indexes``, ``detection_box``.

    Needs an X server on display ``:1`` (hard-coded in EmbodiedBench as ``X_DISPLAY``). The train split is
    :func:`alfred_train_episodes`.
    """

    kind = "eb_alfred"
    module_name = "embodiedbench.envs.eb_alfred.EBAlfEnv"
    spatial_name = "spatial"
    env_options = ("down_sample_ratio", "selected_indexes", "detection_box")
    simulator_step = ALFRED_INSTALL_STEP

    def _check_setup(self, module: Any) -> None:
        check_alfred_setup(module, X_TMP_DIR)

    def _build(self, module: Any, exp_name: str) -> Any:
        env = module.EBAlfEnv(
            eval_set=self.eb_eval_set, exp_name=exp_name, resolution=self.resolution, **self._kwargs
        )
        if self.split == "train":
            self._trajectories = Path(module.ALFRED_DATASET_PATH)
            env.dataset = alfred_train_episodes(Path(module.ALFRED_SPLIT_PATH), self._trajectories)
            env.number_of_episodes = len(env.dataset)
        return env

    def _seek(self, episode_index: int) -> None:
        # EBAlfEnv.reset() plays dataset[_current_episode_num] and then increments it.
        self._env._current_episode_num = episode_index
        entry = self._env.dataset[episode_index]
        # A train episode's instruction is its annotation's own task_desc, read once, when it is first played.
        if "instruction" not in entry:
            path = self._trajectories / entry["task"] / "pp" / f"ann_{entry['repeat_idx']}.json"
            annotations = json.loads(path.read_text())["turk_annotations"]["anns"]
            entry["instruction"] = annotations[entry["repeat_idx"]]["task_desc"]

    def _eb_episode(self) -> int:
        # eb_alfred_evaluator.save_episode_metric: with selected_indexes, the file is named by the split's index.
        selected = list(self._kwargs.get("selected_indexes", [])) if self.split == "eval" else []
        return selected[self.current_episode_index] + 1 if selected else self.current_episode_index + 1


class EBHabitatAdapter(EmbodiedBenchEnv):
    """EB-Habitat (habitat-sim 0.3.0, EGL headless). Options: ``down_sample_ratio``, ``recording``.

    ``recording`` (EmbodiedBench renders a third-person video every step) defaults to ``False`` for throughput.
    The train split is ``datasets/train_validation.pickle`` (``EBHabEnv`` asserts its ``eval_set`` is a subset, so
    that name is accepted while the env is built).
    Every call into the simulator runs in EmbodiedBench's ``envs/eb_habitat`` folder, where habitat finds its
    ``data/`` (EmbodiedBench's evaluator links that folder's ``data`` into its working directory instead).
    """

    kind = "eb_habitat"
    module_name = "embodiedbench.envs.eb_habitat.EBHabEnv"
    spatial_name = "spatial_relationship"
    env_options = ("down_sample_ratio", "recording")
    simulator_step = HABITAT_INSTALL_STEP

    def _check_setup(self, module: Any) -> None:
        self._package: Path = check_habitat_setup(module, self._dataset)

    def _in_simulator_dir(self) -> contextlib.AbstractContextManager:
        return working_directory(self._package)

    @property
    def _dataset(self) -> str:
        """The name of the episodes' ``datasets/<name>.pickle``."""
        return HABITAT_TRAIN_SET if self.split == "train" else self.eb_eval_set

    def _build(self, module: Any, exp_name: str) -> Any:
        options = {"recording": False, **self._kwargs}
        train = self.split == "train"
        with _accepting(module.ValidEvalSets, self._dataset) if train else contextlib.nullcontext():
            env = module.EBHabEnv(
                eval_set=self._dataset, exp_name=exp_name, resolution=self.resolution, **options
            )
        # EmbodiedBench's episode i is the iterator's i-th: habitat.Env took the first at construction (and plays it
        # on the first reset); the iterator's `episodes` is the whole shuffled, scene-grouped order. Read it before
        # any reset, as a later cycle would reshuffle. `env.env.env._env` is the path EBHabEnv takes to habitat.Env.
        self._habitat_env = env.env.env.env._env
        self._episode_order = list(self._habitat_env.episode_iterator.episodes)
        return env

    def _seek(self, episode_index: int) -> None:
        # habitat.Env's `current_episode` setter makes its next reset() play that episode instead of the
        # iterator's next one.
        self._habitat_env.current_episode = self._episode_order[episode_index]
        self._env._current_episode_num = episode_index


def make_embodiedbench_env(
    kind: Literal["eb_alfred", "eb_habitat"],
    *,
    eval_set: str = "base",
    split: Literal["train", "eval"] = "eval",
    resolution: int = 500,
    exp_name: str = "memctrl",
    **kwargs: Any,
) -> EmbodiedBenchEnv:
    """The EmbodiedBench adapter for ``kind``.

    Args:
        kind: ``"eb_alfred"`` or ``"eb_habitat"``.

    Keyword Args:
        eval_set: the subset, one of ``EVAL_SETS``.
        split: ``"eval"`` (the subset's episodes) or ``"train"`` (episodes no subset holds; module docstring).
        resolution: height and width of ``head_rgb`` in pixels.
        exp_name: EmbodiedBench's experiment name.
        **kwargs: ``empty_plan``, ``step_retries``, ``retry_delay_s`` and the adapter's ``env_options``.
    """
    if kind == "eb_alfred":
        return EBAlfredAdapter(eval_set, split=split, resolution=resolution, exp_name=exp_name, **kwargs)
    if kind == "eb_habitat":
        return EBHabitatAdapter(eval_set, split=split, resolution=resolution, exp_name=exp_name, **kwargs)
    raise ValueError(f"kind={kind!r} is not an EmbodiedBench env; valid: {EB_KINDS}")


def eb_subset_name(kind: str, subset: str) -> str:
    """EmbodiedBench's name of MemCtrl's ``subset`` on ``kind``, the folder its results go in: EB-Habitat spells
    ``spatial`` ``spatial_relationship``; other envs (BabyAI-EB) keep MemCtrl's names."""
    adapters = {"eb_alfred": EBAlfredAdapter, "eb_habitat": EBHabitatAdapter}
    return adapters[kind].spatial_name if kind in adapters and subset == "spatial" else subset
