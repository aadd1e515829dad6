"""What the two EmbodiedBench adapters share (``memctrl.envs.embodiedbench`` documents the behaviour): the
constants of EmbodiedBench's evaluator, :func:`classify_unplayable`, and ``EmbodiedBenchEnv``."""

from __future__ import annotations

import contextlib
import json
import logging
import time
from typing import Any, ClassVar, Literal

import numpy as np

from memctrl.backbones.prompts import register_skill_rules
from memctrl.envs.embodiedbench_setup import (
    EmbodiedBenchSimulatorError,
    import_quietly,
    preserved_hydra,
)

log = logging.getLogger(__name__)

EMPTY_PLAN_MODES = ("end", "invalid")
SPLITS = ("train", "eval")
# MemCtrl's subset names; ALFRED spells the spatial subset "spatial", Habitat "spatial_relationship".
EVAL_SETS = ("base", "common_sense", "complex_instruction", "spatial", "visual_appearance", "long_horizon")
MAX_EPISODE_STEPS = 30  # EmbodiedBench's _max_episode_steps (both simulators)
MAX_INVALID_ACTIONS = 10  # EmbodiedBench's _max_invalid_actions (both simulators)
INVALID_PLAN_ID = -1  # EmbodiedBench's planner code for "no executable action": no env step is taken
EMPTY_PLAN_ID = -2  # EmbodiedBench's planner code for an empty plan: the episode ends

# What MemCtrl's full prompt (``backbone.prompt=full``) says about EB-ALFRED's and EB-Habitat's skills, in
# EmbodiedBench's terms (its system prompts' rules, in the second person); EmbodiedBench's own prompts
# (``eb_alfred``, ``eb_habitat``) carry its text verbatim instead.
SKILL_RULES: dict[tuple[str, ...], str] = {
    ("navigate to",): "Navigate to: go next to the named object or place. Only valid if it is in the scene.",
    ("find",): "Find: go to the named object or receptacle. Valid so long as it is present in the scene.",
    (
        "pick up",
    ): "Pick up: pick up the named object. Only valid if you are close to it, hold no other object, "
    "and it is not in a closed receptacle.",
    ("put down",): "Put down: put the object in hand into a nearby receptacle. Only valid while holding one.",
    (
        "place at",
    ): "Place: place the object in hand on the named receptacle. Only valid if you are next to the "
    "receptacle and holding an object.",
    ("drop",): "Drop: let go of the object in hand, without a guaranteed place for it.",
    ("open",): "Open: open the named receptacle. Only valid if it is closed and you are next to it.",
    ("close",): "Close: close the named door or receptacle. Only valid if it is open and you are next to it.",
    (
        "turn on",
        "turn off",
    ): "Turn on / Turn off: switch the named object on or off. Only valid if you are next to it.",
    ("slice",): "Slice: slice the named object. Only valid if it is sliceable and you are next to it.",
}
register_skill_rules("embodiedbench", SKILL_RULES)


def classify_unplayable(response: str) -> Literal["empty_plan", "output_format_error", "invalid_action"]:
    """Which of EmbodiedBench's cases a response that gave no available action is (``VLMPlanner.json_to_action``).

    ``json.loads`` of the response (code fences removed, as EmbodiedBench's ``RemoteModel`` does for models without
    schema decoding) must give an object whose ``executable_plan`` is a list of objects with an ``action_id``;
    anything else is an output-format error. An empty list is an empty plan; otherwise the plan named no
    available action.
    """
    text = str(response).replace("```json", "").replace("```", "").strip()
    try:
        plan = json.loads(text)["executable_plan"]
        [entry["action_id"] for entry in plan]
    except (ValueError, KeyError, TypeError):  # JSONDecodeError is a ValueError
        return "output_format_error"
    return "invalid_action" if plan else "empty_plan"


class EmbodiedBenchEnv:
    """What the two adapters share; build one through ``EBAlfredAdapter``, ``EBHabitatAdapter`` or
    ``make_embodiedbench_env``.

    Args:
        eval_set: the subset, one of ``EVAL_SETS`` (``spatial_relationship`` is accepted for ``spatial``).

    Keyword Args:
        split: ``"eval"``, the subset's episodes, or ``"train"``, the adapter's training episodes, disjoint from
            every subset's (``EBAlfredAdapter``, ``EBHabitatAdapter``); ``eval_set`` still picks the prompt.
        resolution: height and width of ``head_rgb`` in pixels.
        exp_name: EmbodiedBench's experiment name (its log folder, ``running/<env>/<exp_name>``; the adapters
            never call EmbodiedBench's ``save_*`` methods, so nothing is written there).
        empty_plan: ``"end"`` ends the episode on an empty plan, as EmbodiedBench does; ``"invalid"`` counts it
            as an invalid plan and the episode goes on.
        step_retries: retries of a ``reset`` or ``step`` that raised.
        retry_delay_s: seconds between those retries (EmbodiedBench's evaluator sleeps 30).
        **kwargs: the wrapped env's own options, listed in ``env_options`` per adapter.
    """

    kind: ClassVar[str]
    module_name: ClassVar[str]
    spatial_name: ClassVar[str]
    env_options: ClassVar[tuple[str, ...]]
    simulator_step: ClassVar[str]

    def __init__(
        self,
        eval_set: str = "base",
        *,
        split: Literal["train", "eval"] = "eval",
        resolution: int = 500,
        exp_name: str = "memctrl",
        empty_plan: Literal["end", "invalid"] = "end",
        step_retries: int = 2,
        retry_delay_s: float = 30.0,
        **kwargs: Any,
    ):
        unknown = sorted(set(kwargs) - set(self.env_options))
        if unknown:
            raise TypeError(
                f"{type(self).__name__} got unknown options {unknown}; valid: {list(self.env_options)}"
            )
        if split not in SPLITS:
            raise ValueError(f"split={split!r} is not one of {SPLITS}")
        if empty_plan not in EMPTY_PLAN_MODES:
            raise ValueError(f"empty_plan={empty_plan!r} is not one of {EMPTY_PLAN_MODES}")
        if step_retries < 0 or retry_delay_s < 0:
            raise ValueError(
                f"step_retries and retry_delay_s must be >= 0, got {step_retries}, {retry_delay_s}"
            )
        self.eval_set = eval_set
        self.eb_eval_set = self._eb_eval_set(eval_set)
        self.split = split
        self.resolution = resolution
        self.empty_plan = empty_plan
        self.step_retries = step_retries
        self.retry_delay_s = retry_delay_s
        self._kwargs = kwargs
        module = import_quietly(self.module_name, self.simulator_step)
        self._check_setup(module)
        with preserved_hydra(), self._in_simulator_dir():
            self._env = self._build(module, exp_name)
        self.number_of_episodes = int(
            self._env.number_of_episodes
        )  # Habitat's is a float (× down_sample_ratio)
        self.language_skill_set: list[str] = list(self._env.language_skill_set)
        self.episode_language_instruction = ""
        self.current_episode_index = -1
        self.last_observation: dict[str, Any] | None = None
        self._name_to_id: dict[str, int] = {}
        self._done = True
        self._env_step = 0
        self._task_success = 0.0
        self._task_progress = 0.0
        self._subgoal_reward: float | None = None

    # -- the embodied-env interface ------------------------------------------------------------------------

    def reset(self, episode_index: int | None = None) -> dict[str, Any]:
        """Start EmbodiedBench's episode ``episode_index`` of the subset (the next one, wrapping, when ``None``)."""
        if episode_index is None:
            episode_index = (self.current_episode_index + 1) % self.number_of_episodes
        if not 0 <= episode_index < self.number_of_episodes:
            raise ValueError(
                f"episode_index={episode_index} is out of range for {self.kind}/{self.eb_eval_set}: "
                f"valid 0..{self.number_of_episodes - 1}"
            )

        def seek_and_reset() -> dict[str, Any]:
            self._seek(episode_index)
            return self._env.reset()

        raw, errors = self._retrying(seek_and_reset)
        if raw is None:
            raise EmbodiedBenchSimulatorError(
                f"{self.kind}/{self.eb_eval_set} episode {episode_index} failed to reset "
                f"{len(errors)} times (step_retries={self.step_retries}); last: {errors[-1]}"
            )
        self.current_episode_index = episode_index
        self.language_skill_set = list(self._env.language_skill_set)
        self._name_to_id = {}
        for action_id, name in enumerate(self.language_skill_set):
            self._name_to_id.setdefault(name, action_id)
        self.episode_language_instruction = self._env.episode_language_instruction
        self._done = False
        self._env_step = 0
        self._task_success = self._task_progress = 0.0
        self._subgoal_reward = None
        self.last_observation = self._observation(raw)
        return self.last_observation

    def step(
        self, action: int | str, reasoning: str = "", context: list[dict[str, Any]] | None = None
    ) -> tuple[dict[str, Any], float, bool, dict[str, Any]]:
        """Execute one action (an id or a name from ``language_skill_set``); ``reasoning`` is the raw response."""
        if self._done:
            raise RuntimeError(f"the {self.kind} episode is over (done was returned); call reset() first")
        action_id = self._action_id(action)
        if action_id is None:
            return self._unplayable(action, reasoning)
        # Python int: EBAlfEnv dispatches on `type(action) == int`, EBHabEnv indexes its action list with it.
        result, errors = self._retrying(lambda: self._env.step(action_id, reasoning=reasoning))
        if result is None:
            return self._simulator_failure(action_id, reasoning, errors)
        raw, reward, done, info = result
        info = dict(info)
        elapsed = info["episode_elapsed_seconds"]  # EBHabEnv: a 1-tuple (a trailing comma in its step())
        info.update(
            task_success=float(info["task_success"]),
            task_progress=float(info["task_progress"]),
            last_action_success=float(info["last_action_success"]),
            env_step=int(info["env_step"]),
            action_id=int(info["action_id"]),
            episode_elapsed_seconds=float(elapsed[0] if isinstance(elapsed, tuple) else elapsed),
            # What the evaluator's result file holds when the episode ends here: json.dump writes the 1-tuple
            # as a one-element list, so EB-Habitat's files hold [seconds], EB-ALFRED's a float.
            eb_episode_elapsed_seconds=[float(elapsed[0])] if isinstance(elapsed, tuple) else float(elapsed),
            reward=float(reward),
            eb_episode=self._eb_episode(),
        )
        if errors:
            info["simulator_retries"] = len(errors)
        self._env_step = info["env_step"]
        self._task_success, self._task_progress = info["task_success"], info["task_progress"]
        if "subgoal_reward" in info:
            self._subgoal_reward = float(info["subgoal_reward"])
        self._done = bool(done) or self._limits_reached()
        self.last_observation = self._observation(raw)
        return self.last_observation, info["reward"], self._done, info

    def close(self) -> None:
        with self._in_simulator_dir():
            self._env.close()

    # -- helpers -------------------------------------------------------------------------------------------

    def _retrying(self, call: Any) -> tuple[Any, list[str]]:
        """``call()``'s result (``None`` if it raised every time) and the errors it raised on the way."""
        errors: list[str] = []
        for attempt in range(self.step_retries + 1):
            if attempt:
                time.sleep(self.retry_delay_s)
            try:
                with self._in_simulator_dir():
                    return call(), errors
            except Exception as err:  # AI2-THOR, Unity and habitat-sim raise their own types
                errors.append(f"{type(err).__name__}: {err}")
                log.warning(
                    "%s raised %s (try %d of %d)", self.kind, errors[-1], attempt + 1, self.step_retries + 1
                )
        return None, errors

    def _action_id(self, action: int | str) -> int | None:
        """The id of ``action`` in this episode's action list; ``None`` when it is not a valid action."""
        if isinstance(action, str):
            return self._name_to_id.get(action)
        if isinstance(action, (int, np.integer)) and not isinstance(action, bool):
            return int(action) if 0 <= action < len(self.language_skill_set) else None
        raise TypeError(
            f"action must be an int id or a name from language_skill_set, got {type(action).__name__}"
        )

    def _unplayable(
        self, action: int | str, reasoning: str
    ) -> tuple[dict[str, Any], float, bool, dict[str, Any]]:
        case = classify_unplayable(reasoning) if action == "" else "invalid_action"
        if case == "empty_plan" and self.empty_plan == "end":
            # EmbodiedBench's evaluator on a -2 plan: empty_plan = 1 and break, with no reward and no invalid count.
            self._done = True
            info = self._plan_info(EMPTY_PLAN_ID, "empty plan", reasoning, 0.0,
                                   "The plan was empty: the episode ends.")  # fmt: skip
            return self.last_observation, 0.0, True, info
        # EmbodiedBench's evaluator on a -1 plan: `env._cur_invalid_actions += 1`, reward -1, no env step.
        self._env._cur_invalid_actions += 1
        if action == "":
            feedback = "Last action is invalid. The plan held no action from the available actions."
        else:
            feedback = (
                f"Last action is invalid. {action!r} is not one of the available actions "
                f"(ids 0 ~ {len(self.language_skill_set) - 1})."
            )
        info = self._plan_info(INVALID_PLAN_ID, "invalid action", reasoning, -1.0, feedback)
        info["output_format_error"] = case == "output_format_error"
        self._done = self._limits_reached()
        return self.last_observation, -1.0, self._done, info

    def _simulator_failure(
        self, action_id: int, reasoning: str, errors: list[str]
    ) -> tuple[dict[str, Any], float, bool, dict[str, Any]]:
        self._done = True
        info = self._plan_info(action_id, self.language_skill_set[action_id], reasoning, 0.0,
                               f"The simulator failed: {errors[-1]}")  # fmt: skip
        info["simulator_error"] = "; ".join(errors)
        log.error("%s episode %d ends: the simulator failed %d times", self.kind, self.current_episode_index,
                  len(errors))  # fmt: skip
        return self.last_observation, 0.0, True, info

    def _plan_info(
        self, action_id: int, description: str, reasoning: str, reward: float, feedback: str
    ) -> dict:
        """The info of an agent step that took no env step, from the episode's last known state."""
        # The evaluator's placeholder info after a -1 / -2 plan has no episode_elapsed_seconds, so its result file
        # holds `time.time() - env._episode_start_time`, a float for both simulators.
        elapsed = time.time() - self._env._episode_start_time
        info = {
            "task_success": self._task_success,
            "task_progress": self._task_progress,
            "last_action_success": 0.0,
            "env_feedback": feedback,
            "instruction": self.episode_language_instruction,
            "env_step": self._env_step,
            "action_id": action_id,
            "action_description": description,
            "reasoning": reasoning,
            "episode_elapsed_seconds": elapsed,
            "eb_episode_elapsed_seconds": elapsed,
            "reward": reward,
            "eb_episode": self._eb_episode(),
        }
        if self._subgoal_reward is not None:
            info["subgoal_reward"] = self._subgoal_reward
        return info

    def _limits_reached(self) -> bool:
        return self._env_step >= MAX_EPISODE_STEPS or self._env._cur_invalid_actions >= MAX_INVALID_ACTIONS

    def _observation(self, raw: dict[str, Any]) -> dict[str, Any]:
        # A copy: memory entries keep observations for the whole episode; the simulator may reuse its buffer.
        rgb = np.array(raw["head_rgb"], dtype=np.uint8)
        if rgb.ndim != 3 or rgb.shape[-1] != 3:
            raise ValueError(f"{self.kind} head_rgb should be (H, W, 3), got shape {rgb.shape}")
        return {"head_rgb": rgb, "description": "", "env_step": self._env_step, "eval_set": self.eb_eval_set,
                "objects": [], "carrying": None}  # fmt: skip

    def _eb_eval_set(self, eval_set: str) -> str:
        name = "spatial" if eval_set == "spatial_relationship" else eval_set
        if name not in EVAL_SETS:
            raise ValueError(
                f"eval_set={eval_set!r} is not an EmbodiedBench subset; valid: {list(EVAL_SETS)}"
            )
        return self.spatial_name if name == "spatial" else name

    # -- per simulator -------------------------------------------------------------------------------------

    def _in_simulator_dir(self) -> contextlib.AbstractContextManager:
        """The working directory the simulator needs while it runs (none by default)."""
        return contextlib.nullcontext()

    def _check_setup(self, module: Any) -> None:
        raise NotImplementedError

    def _build(self, module: Any, exp_name: str) -> Any:
        raise NotImplementedError

    def _seek(self, episode_index: int) -> None:
        """Make the wrapped env's next ``reset()`` play ``episode_index``."""
        raise NotImplementedError

    def _eb_episode(self) -> int:
        """EmbodiedBench's 1-based number of the current episode, the ``i`` of ``episode_{i}_final_res.json``."""
        return self.current_episode_index + 1
