"""EmbodiedBench's EB-ALFRED and EB-Habitat behind the embodied-env interface the MemCtrl pipeline uses.

``EBAlfredAdapter`` wraps ``embodiedbench.envs.eb_alfred.EBAlfEnv.EBAlfEnv`` and ``EBHabitatAdapter`` wraps
``embodiedbench.envs.eb_habitat.EBHabEnv.EBHabEnv`` (EmbodiedBench commit ``b247936``; the 2026 versions keep
the same reset/step/info contract). ``make_embodiedbench_env(kind, ...)`` picks one. EmbodiedBench is imported
only when an adapter is built, so MemCtrl installs and tests without it.

The interface, shared with ``BabyAIEBEnv``:
    ``reset(episode_index=None) -> obs`` and ``step(action, reasoning="", context=None) -> (obs, reward, done,
    info)``; attributes ``language_skill_set``, ``episode_language_instruction``, ``number_of_episodes``,
    ``current_episode_index``, ``last_observation``. ``obs`` holds ``head_rgb`` (uint8, H×W×3), ``description``
    (always ``""``: EmbodiedBench gives no text description of the view), ``env_step``, ``objects = []`` and
    ``carrying = None``. ``context`` is accepted and ignored: EmbodiedBench has no memory rule.

**Which env step the memory gate sees.** One agent step here is one planner call *and* one env step: the pipeline
executes the first action of the plan, then replans from the next observation. EmbodiedBench's own evaluator
executes the whole plan open-loop (up to 30 env steps per call, stopping at the first failure), so a gate placed
there would see only the observation each plan started from. We replan because the gate decides per observation:
the memory entry is ``(O_c, a)``, the observation and the action taken *at* it, and an observation nobody planned
from has no action of its own to pair with. EmbodiedBench's 2026 ``memory_compression`` mode makes the same choice
(it executes ``action[0]`` and replans). The price is one MLLM call per env step instead of one per plan.

**Invalid plans.** An action that is not in ``language_skill_set`` (the pipeline hands over ``""`` when no action
could be decoded from the response) is what EmbodiedBench's evaluator calls a ``-1`` plan: it spends one of the 10
invalid actions, reward ``-1``, and **no env step** is taken (``env_step`` stays put; ``info["action_id"] == -1``).
EmbodiedBench would also end the episode on an *empty* plan (``-2``); we cannot tell an empty plan from an
unreadable one once decoded, so both count as invalid. Episodes end after 30 env steps, 10 invalid actions
(failed env steps and invalid plans together, EmbodiedBench's own counter) or success.

**Episodes.** ``reset(i)`` plays episode ``i`` of the subset (dataset order); ``reset()`` plays the next one and
wraps after the last. ALFRED rebuilds its action list on every reset (scene-specific instances such as
``find a Cabinet_2``; 171-298 actions), so read ``language_skill_set`` after each reset. Habitat's list is fixed
(about 70 actions) and its env takes integer ids only; names are mapped to ids here for both simulators.
EmbodiedBench ships only evaluation episodes for its subsets: ``split="train"`` plays the same episodes as
``"eval"``.

**Setup.** EmbodiedBench's conda env is Python 3.9 / torch 2.4, MemCtrl needs Python >= 3.10: install the
EmbodiedBench package (``pip install -e <EmbodiedBench> --no-deps``) and its simulator into MemCtrl's env. A
missing install, X server (ALFRED) or dataset (Habitat's Git-LFS pickles) raises ``EmbodiedBenchSetupError``
naming the setup step. Neither simulator was run while writing this module; it is tested against a double that
follows EmbodiedBench's documented reset/step/info contract (``tests/fake_embodiedbench.py``).

Results in EmbodiedBench's own per-episode format are written from the step infos by ``memctrl.experts.results``.

Examples:
    >>> env = make_embodiedbench_env("eb_habitat", eval_set="spatial")  # doctest: +SKIP
    >>> obs = env.reset(episode_index=3)  # doctest: +SKIP
    >>> obs, reward, done, info = env.step("navigate to the sofa")  # doctest: +SKIP
"""

from __future__ import annotations

import importlib
import time
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np

from memctrl.errors import MemCtrlError

EB_KINDS = ("eb_alfred", "eb_habitat")
SPLITS = ("train", "eval")
# MemCtrl's subset names; ALFRED spells the spatial subset "spatial", Habitat "spatial_relationship".
EVAL_SETS = ("base", "common_sense", "complex_instruction", "spatial", "visual_appearance", "long_horizon")
MAX_EPISODE_STEPS = 30  # EmbodiedBench's _max_episode_steps (both simulators)
MAX_INVALID_ACTIONS = 10  # EmbodiedBench's _max_invalid_actions (both simulators)
INVALID_PLAN_ID = -1  # EmbodiedBench's planner code for "no executable action": no env step is taken
X_TMP_DIR = "/tmp"  # an X server on display :N leaves .X11-unix/XN (its socket) and .XN-lock here

EB_INSTALL_STEP = (
    "clone https://github.com/EmbodiedBench/EmbodiedBench (commit b247936) and run "
    "`pip install -e . --no-deps` in it, inside this Python env"
)


class EmbodiedBenchSetupError(MemCtrlError, RuntimeError):
    """EmbodiedBench, its simulator, its display or its data is missing; the message names the setup step."""


class EmbodiedBenchEnv:
    """What the two adapters share; build one through ``EBAlfredAdapter``, ``EBHabitatAdapter`` or
    ``make_embodiedbench_env``.

    Args:
        eval_set: the subset, one of ``EVAL_SETS`` (``spatial_relationship`` is accepted for ``spatial``).

    Keyword Args:
        resolution: height and width of ``head_rgb`` in pixels.
        exp_name: EmbodiedBench's experiment name (its log folder, ``running/<env>/<exp_name>``; the adapters
            never call EmbodiedBench's ``save_*`` methods, so nothing is written there).
        **kwargs: the wrapped env's own options, listed in ``env_options`` per adapter.
    """

    kind: ClassVar[str]
    module_name: ClassVar[str]
    class_name: ClassVar[str]
    spatial_name: ClassVar[str]
    env_options: ClassVar[tuple[str, ...]]
    simulator_step: ClassVar[str]

    def __init__(
        self, eval_set: str = "base", *, resolution: int = 500, exp_name: str = "memctrl", **kwargs: Any
    ):
        unknown = sorted(set(kwargs) - set(self.env_options))
        if unknown:
            raise TypeError(
                f"{type(self).__name__} got unknown options {unknown}; valid: {list(self.env_options)}"
            )
        self.eval_set = eval_set
        self.eb_eval_set = self._eb_eval_set(eval_set)
        self.resolution = resolution
        self._kwargs = kwargs
        module = self._import_module()
        self._check_setup(module)
        self._env = self._build(module, exp_name)
        self.number_of_episodes = self._episode_count()
        self.language_skill_set: list[str] = list(self._env.language_skill_set)
        self.episode_language_instruction = ""
        self.current_episode_index = -1
        self.last_observation: dict[str, Any] | None = None
        self._name_to_id: dict[str, int] = {}
        self._done = True
        self._env_step = 0
        self._task_success = 0.0
        self._task_progress = 0.0
        self._episode_start = time.time()

    # -- the embodied-env interface ------------------------------------------------------------------------

    def reset(self, episode_index: int | None = None) -> dict[str, Any]:
        """Start episode ``episode_index`` of the subset (the next one, wrapping, when ``None``)."""
        if episode_index is None:
            episode_index = (self.current_episode_index + 1) % self.number_of_episodes
        if not 0 <= episode_index < self.number_of_episodes:
            raise ValueError(
                f"episode_index={episode_index} is out of range for {self.kind}/{self.eb_eval_set}: "
                f"valid 0..{self.number_of_episodes - 1}"
            )
        self._seek(episode_index)
        raw = self._env.reset()
        self.current_episode_index = episode_index
        self.language_skill_set = list(self._env.language_skill_set)
        self._name_to_id = {}
        for action_id, name in enumerate(self.language_skill_set):
            self._name_to_id.setdefault(name, action_id)
        self.episode_language_instruction = self._env.episode_language_instruction
        self._done = False
        self._env_step = 0
        self._task_success = self._task_progress = 0.0
        self._episode_start = time.time()
        self.last_observation = self._observation(raw)
        return self.last_observation

    def step(
        self, action: int | str, reasoning: str = "", context: list[dict[str, Any]] | None = None
    ) -> tuple[dict[str, Any], float, bool, dict[str, Any]]:
        """Execute one action (an id or a name from ``language_skill_set``); ``context`` is ignored."""
        if self._done:
            raise RuntimeError(f"the {self.kind} episode is over (done was returned); call reset() first")
        action_id = self._action_id(action)
        if action_id is None:
            return self._invalid_plan(action, reasoning)
        # Python int: EBAlfEnv dispatches on `type(action) == int`, EBHabEnv indexes its action list with it.
        raw, reward, done, info = self._env.step(action_id, reasoning=reasoning)
        info = dict(info)
        elapsed = info["episode_elapsed_seconds"]
        info.update(
            task_success=float(info["task_success"]),
            task_progress=float(info["task_progress"]),
            last_action_success=float(info["last_action_success"]),
            env_step=int(info["env_step"]),
            action_id=int(info["action_id"]),
            # EBHabEnv stores a 1-tuple here (a trailing comma in its step()).
            episode_elapsed_seconds=float(elapsed[0] if isinstance(elapsed, tuple) else elapsed),
            reward=float(reward),
        )
        self._env_step = info["env_step"]
        self._task_success, self._task_progress = info["task_success"], info["task_progress"]
        self._done = bool(done) or self._limits_reached()
        self.last_observation = self._observation(raw)
        return self.last_observation, info["reward"], self._done, info

    def close(self) -> None:
        self._env.close()

    # -- helpers -------------------------------------------------------------------------------------------

    def _action_id(self, action: int | str) -> int | None:
        """The id of ``action`` in this episode's action list; ``None`` when it is not a valid action."""
        if isinstance(action, str):
            return self._name_to_id.get(action)
        if isinstance(action, (int, np.integer)) and not isinstance(action, bool):
            return int(action) if 0 <= action < len(self.language_skill_set) else None
        raise TypeError(
            f"action must be an int id or a name from language_skill_set, got {type(action).__name__}"
        )

    def _invalid_plan(
        self, action: int | str, reasoning: str
    ) -> tuple[dict[str, Any], float, bool, dict[str, Any]]:
        # EmbodiedBench's evaluator on a -1 plan: `env._cur_invalid_actions += 1`, reward -1, no env step.
        self._env._cur_invalid_actions += 1
        if action == "":
            feedback = "Last action is invalid. The plan held no action from the available actions."
        else:
            feedback = (
                f"Last action is invalid. {action!r} is not one of the available actions "
                f"(ids 0 ~ {len(self.language_skill_set) - 1})."
            )
        info = {
            "task_success": self._task_success,
            "task_progress": self._task_progress,
            "last_action_success": 0.0,
            "env_feedback": feedback,
            "instruction": self.episode_language_instruction,
            "env_step": self._env_step,
            "action_id": INVALID_PLAN_ID,
            "action_description": "invalid action",
            "reasoning": reasoning,
            "episode_elapsed_seconds": time.time() - self._episode_start,
            "reward": -1.0,
        }
        self._done = self._limits_reached()
        return self.last_observation, -1.0, self._done, info

    def _limits_reached(self) -> bool:
        return self._env_step >= MAX_EPISODE_STEPS or self._env._cur_invalid_actions >= MAX_INVALID_ACTIONS

    def _observation(self, raw: dict[str, Any]) -> dict[str, Any]:
        # A copy: memory entries keep observations for the whole episode; the simulator may reuse its buffer.
        rgb = np.array(raw["head_rgb"], dtype=np.uint8)
        if rgb.ndim != 3 or rgb.shape[-1] != 3:
            raise ValueError(f"{self.kind} head_rgb should be (H, W, 3), got shape {rgb.shape}")
        return {
            "head_rgb": rgb,
            "description": "",
            "env_step": self._env_step,
            "objects": [],
            "carrying": None,
        }

    def _eb_eval_set(self, eval_set: str) -> str:
        name = "spatial" if eval_set == "spatial_relationship" else eval_set
        if name not in EVAL_SETS:
            raise ValueError(
                f"eval_set={eval_set!r} is not an EmbodiedBench subset; valid: {list(EVAL_SETS)}"
            )
        return self.spatial_name if name == "spatial" else name

    def _import_module(self) -> Any:
        try:
            return importlib.import_module(self.module_name)
        except ModuleNotFoundError as err:
            if err.name is not None and err.name.split(".")[0] == "embodiedbench":
                raise EmbodiedBenchSetupError(
                    f"EmbodiedBench is not installed (`import {self.module_name}` failed): {EB_INSTALL_STEP}; "
                    f"then {self.simulator_step}"
                ) from err
            raise EmbodiedBenchSetupError(
                f"{self.module_name} needs the missing module {err.name!r}: {self.simulator_step}"
            ) from err

    # -- per simulator -------------------------------------------------------------------------------------

    def _check_setup(self, module: Any) -> None:
        raise NotImplementedError

    def _build(self, module: Any, exp_name: str) -> Any:
        raise NotImplementedError

    def _episode_count(self) -> int:
        raise NotImplementedError

    def _seek(self, episode_index: int) -> None:
        """Make the wrapped env's next ``reset()`` play ``episode_index``."""
        raise NotImplementedError


class EBAlfredAdapter(EmbodiedBenchEnv):
    """EB-ALFRED (AI2-THOR 2.1.0). Options: ``down_sample_ratio``, ``selected_indexes``, ``detection_box``.

    Needs an X server on display ``:1`` (hard-coded in EmbodiedBench as ``X_DISPLAY``).
    """

    kind = "eb_alfred"
    module_name = "embodiedbench.envs.eb_alfred.EBAlfEnv"
    class_name = "EBAlfEnv"
    spatial_name = "spatial"
    env_options = ("down_sample_ratio", "selected_indexes", "detection_box")
    simulator_step = "`pip install ai2thor==2.1.0` (EmbodiedBench README, EB-ALFRED setup)"

    def _check_setup(self, module: Any) -> None:
        display = module.X_DISPLAY
        socket, lock = Path(X_TMP_DIR, ".X11-unix", f"X{display}"), Path(X_TMP_DIR, f".X{display}-lock")
        if not socket.exists() and not lock.exists():
            raise EmbodiedBenchSetupError(
                f"EB-ALFRED needs an X server on display :{display} (neither {socket} nor {lock}): start one with "
                f"`Xvfb :{display} -screen 0 1024x768x24 &` or, with root and an NVIDIA driver, "
                f"`python -m embodiedbench.envs.eb_alfred.scripts.startx {display}` (EmbodiedBench README)"
            )
        data = Path(module.__file__).parent / "data" / "json_2.1.0"
        if not data.is_dir():
            raise EmbodiedBenchSetupError(
                f"EB-ALFRED trajectories are missing ({data}): `git clone "
                f"https://huggingface.co/datasets/EmbodiedBench/EB-ALFRED {data}` (EmbodiedBench README)"
            )

    def _build(self, module: Any, exp_name: str) -> Any:
        return module.EBAlfEnv(
            eval_set=self.eb_eval_set, exp_name=exp_name, resolution=self.resolution, **self._kwargs
        )

    def _episode_count(self) -> int:
        return int(self._env.number_of_episodes)

    def _seek(self, episode_index: int) -> None:
        # EBAlfEnv.reset() plays dataset[_current_episode_num] and then increments it.
        self._env._current_episode_num = episode_index


class EBHabitatAdapter(EmbodiedBenchEnv):
    """EB-Habitat (habitat-sim 0.3.0, EGL headless). Options: ``down_sample_ratio``, ``recording``.

    ``recording`` (EmbodiedBench renders a third-person video every step) defaults to ``False`` for throughput.
    Habitat resolves its scene assets (``data/replica_cad``) from the working directory, as EmbodiedBench's
    evaluator does after linking ``data`` there.
    """

    kind = "eb_habitat"
    module_name = "embodiedbench.envs.eb_habitat.EBHabEnv"
    class_name = "EBHabEnv"
    spatial_name = "spatial_relationship"
    env_options = ("down_sample_ratio", "recording")
    simulator_step = (
        "`conda install habitat-sim==0.3.0 withbullet headless -c conda-forge -c aihabitat` and "
        "`pip install -e habitat-lab` (habitat-lab v0.3.0; EmbodiedBench README, EB-Habitat setup)"
    )

    def _check_setup(self, module: Any) -> None:
        package = Path(module.__file__).parent
        pickle = package / "datasets" / f"{self.eb_eval_set}.pickle"
        if not pickle.is_file():
            raise EmbodiedBenchSetupError(
                f"EB-Habitat episodes are missing ({pickle}): run `git lfs pull` in EmbodiedBench"
            )
        with pickle.open("rb") as f:
            if f.read(24).startswith(b"version https://git-lfs"):
                raise EmbodiedBenchSetupError(
                    f"{pickle} is a Git-LFS pointer, not the episodes: run `git lfs pull` in EmbodiedBench "
                    "(EmbodiedBench issue #11)"
                )
        scenes = Path.cwd() / "data" / "replica_cad"
        if not scenes.is_dir():
            raise EmbodiedBenchSetupError(
                f"EB-Habitat scene assets are not at {scenes} (habitat resolves data/ from the working directory): "
                f"download them with `python -m habitat_sim.utils.datasets_download --uids rearrange_task_assets` "
                f"inside {package}, then `ln -s {package / 'data'} data` here (EmbodiedBench README)"
            )

    def _build(self, module: Any, exp_name: str) -> Any:
        options = {"recording": False, **self._kwargs}
        return module.EBHabEnv(
            eval_set=self.eb_eval_set, exp_name=exp_name, resolution=self.resolution, **options
        )

    def _episode_count(self) -> int:
        # EBHabEnv's count is a float (dataset size × down_sample_ratio); its evaluator plays the first ones.
        return int(self._env.number_of_episodes)

    def _seek(self, episode_index: int) -> None:
        # habitat.Env's `current_episode` setter makes its next reset() play that episode instead of the
        # iterator's next one; `env.env.env._env` is the path EBHabEnv itself takes to the habitat.Env.
        habitat_env = self._env.env.env.env._env
        habitat_env.current_episode = self._env.dataset.episodes[episode_index]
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
        split: ``"train"`` or ``"eval"``; both play the subset's episodes (EmbodiedBench has no training split).
        resolution: height and width of ``head_rgb`` in pixels.
        exp_name: EmbodiedBench's experiment name.
        **kwargs: the adapter's ``env_options``.
    """
    if split not in SPLITS:
        raise ValueError(f"split={split!r} is not one of {SPLITS}")
    if kind == "eb_alfred":
        return EBAlfredAdapter(eval_set, resolution=resolution, exp_name=exp_name, **kwargs)
    if kind == "eb_habitat":
        return EBHabitatAdapter(eval_set, resolution=resolution, exp_name=exp_name, **kwargs)
    raise ValueError(f"kind={kind!r} is not an EmbodiedBench env; valid: {EB_KINDS}")
