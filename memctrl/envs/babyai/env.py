"""BabyAI-EB: an EmbodiedBench-style skill benchmark over BabyAI worlds that runs on a CPU in milliseconds.

``BabyAIEBEnv`` mirrors EmbodiedBench's ``EBHabEnv`` (``reset`` / ``step(action, reasoning)`` returning the old
gym 4-tuple, ``language_skill_set``, ``episode_language_instruction``, ``number_of_episodes``) over worlds from
BabyAI's ``RoomGridLevel`` (four rooms joined by doors, some locked, distractors; see ``babyai_worlds``), with
success decided by BabyAI's instruction verifiers fed every low-level action (see ``babyai_tasks``).

Subsets (``eval_set``): ``base`` (one goal), ``common_sense`` (the target named by what it is for),
``complex_instruction`` (a condition settled by what the agent sees, plus a distracting note), ``spatial``
(relative to another object or to the starting view, after a first goal elsewhere) and ``long_horizon``
(3-4 goals in sequence). ``split="eval"``: a fixed list of ``EVAL_EPISODES`` seeded episodes per subset;
``split="train"``: ``TRAIN_EPISODES`` episodes from a disjoint range of world seeds; ``split="val"``: another
``EVAL_EPISODES`` per subset, disjoint from both, held out for choosing settings so that the eval split is not
used for it. The same ``seed`` and episode index always give the same episode, images included.

Skills (``language_skill_set``, in this order; names are unique because every object and door has a unique
colour+type): ``navigate to the {color} {type}`` for every object and door, ``pick up the {color} {type}`` for
every object, ``put down the object in hand``, ``open the {color} door``, ``turn left``, ``turn right``,
``go through the {color} door``. Objects the instruction names but the world lacks (a false condition) are
listed too, so the list never gives away what exists. Each skill runs as BabyAI low-level actions planned with
BFS on the true map (closed doors block, open doors do not; objects block). Validity rules:

- navigate to X: X exists, is not in hand and can be reached; ends next to X and facing it.
- pick up X: hands empty and X in one of the four cells next to the agent (the agent turns to it).
- put down: something in hand. Into the cell ahead if it is free; when facing an object (after navigating to
  it), the agent side-steps to put it down *next to that object* (as EmbodiedBench puts on the receptacle last
  navigated to); when facing a wall or door, or when no cell next to the object will do, into the nearest free
  cell. Never into the cells either side of a door, nor where it would wall an object in.
- open the D door: D closed and next to the agent; a locked door opens only while the agent carries its key.
- turn left / turn right: always valid (a 90° turn).
- go through the D door: D open and reachable; ends one cell past D facing away from it.

The memory rule (this is what makes memory selection matter): ``step(..., context=...)`` is told which past
observation dicts the agent still holds in its context. ``navigate to`` and ``go through`` then work only for
an object or door in the current view (``last_observation["objects"]``) or in the ``objects`` of one of those
context observations (matched by name); otherwise the action is invalid with "You have not seen the X;
explore to find it." Path planning itself still uses the true map. ``context=None`` turns the rule off, and
navigation behaves as in EmbodiedBench (the oracle expert plays that way).

Observation (a dict, from ``reset`` and ``step``): ``head_rgb`` (uint8 ``(resolution, resolution, 3)``, the
agent's point of view rendered by minigrid; absent with ``render=False``), ``description`` (text: room, heading,
objects in view with colour, type, door state, direction and distance, what is carried), ``symbolic`` (uint8
``(7, 7, 3)``, minigrid's egocentric encoding), ``objects`` (one dict per visible object or door: ``name``,
``type``, ``color``, ``state`` (open/closed/locked for doors, else ``None``), ``direction``
(left/ahead/right), ``distance`` (Manhattan, in cells), ``room`` (``(i, j)``; a door reports the agent's side
when the agent is in one of its rooms)), ``carrying`` (a name or ``None``), ``agent_room`` and ``env_step``.

``info`` has EmbodiedBench's keys: ``task_success``, ``task_progress`` (fraction of goals done),
``last_action_success``, ``env_feedback`` ("Last action executed successfully." or "Last action is invalid.
<why>"), ``instruction``, ``env_step``, ``action_id`` (-1 when not in the list), ``action_description`` and
``reasoning``. ``reward`` is 1.0 on the success step, else 0.0. An episode ends on success, on failure (a
conditional's ruled-out branch done), after ``MAX_STEPS`` skill steps (invalid ones count, as in EmbodiedBench)
or after ``MAX_INVALID`` invalid actions. Bad input (unknown name, out-of-range id, wrong type, impossible now)
is an invalid action with an explanatory feedback, never an exception.
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence
from typing import Any

import numpy as np
from minigrid.core.roomgrid import RoomGrid
from minigrid.envs.babyai.core.roomgrid_level import RoomGridLevel
from PIL import Image

from memctrl.envs.babyai.instructions import OBJECT_TYPES
from memctrl.envs.babyai.skills import (
    PICKABLE,
    UNSEEN_EFFECT_SKILLS,
    SkillError,
    SkillPlanner,
    manhattan,
    parse_skill,
    visible_positions,
)
from memctrl.envs.babyai.tasks import Task
from memctrl.envs.babyai.worlds import Reject, generate

SUBSETS = ("base", "common_sense", "complex_instruction", "spatial", "long_horizon")
SPLITS = ("eval", "train", "val")
_SEED_SPLITS = ("eval", "train")  # the seed layout predates "val", which lives inside eval's range (below)
VAL_OFFSET = 500_000  # val episode i has eval's world seed base + VAL_OFFSET + i: no eval or train seed
EVAL_EPISODES = 50
TRAIN_EPISODES = 10_000
MAX_STEPS = 30  # EmbodiedBench's _max_episode_steps
MAX_INVALID = 10  # EmbodiedBench's _max_invalid_actions
SUCCESS_FEEDBACK = "Last action executed successfully."
_TYPE_ORDER = {t: k for k, t in enumerate((*OBJECT_TYPES, "door"))}
_HEADINGS = ("east", "south", "west", "north")


class BabyAIEBLevel(RoomGridLevel):
    """A BabyAI ``RoomGridLevel`` (2×2 rooms) whose worlds and missions come from ``babyai_worlds``."""

    def __init__(self, subset: str):
        self.subset = subset
        self.defer_obs = False
        self.task: Task | None = None
        # A fixed, unreachable max_steps: the skill-step limit is BabyAI-EB's, not minigrid's.
        super().__init__(room_size=7, num_rows=2, num_cols=2, max_steps=10**9)

    def _gen_grid(self, width: int, height: int) -> None:
        for _ in range(1000):
            RoomGrid._gen_grid(self, width, height)
            try:
                self.task = generate(self, self.subset)
                break
            except (Reject, RecursionError):
                continue  # BabyAI's rejection sampling, without its prints
        else:
            raise RuntimeError(f"could not generate a {self.subset!r} world in 1000 tries")
        self.instrs = self.task.verifier
        self.mission = self.surface = self.task.text

    def num_navs_needed(self, instr) -> int:
        # Only sizes minigrid's own step limit, which max_steps fixes; BabyAI's version rejects our verifiers.
        return 1

    def gen_obs(self):
        # Skills run many low-level steps; only the last one's observation is looked at (built by the env).
        return {} if self.defer_obs else super().gen_obs()

    def room_of(self, pos) -> tuple[int, int]:
        return int(pos[0]) // (self.room_size - 1), int(pos[1]) // (self.room_size - 1)


def episode_seed(seed: int, subset: str, split: str, index: int) -> int:
    """The minigrid world seed of one episode; eval, train and val draw from disjoint ranges."""
    row = _SEED_SPLITS.index("eval" if split == "val" else split)
    base = ((seed * len(SUBSETS) + SUBSETS.index(subset)) * len(_SEED_SPLITS) + row) * 10**6
    return base + (VAL_OFFSET if split == "val" else 0) + index


class BabyAIEBEnv:
    """BabyAI-EB, one subset and split (see the module docstring for the skills, the memory rule, the obs).

    Args:
        eval_set: one of ``SUBSETS``.
        split: ``"eval"`` (``EVAL_EPISODES`` fixed episodes), ``"train"`` (``TRAIN_EPISODES``) or ``"val"``
            (``EVAL_EPISODES`` held-out episodes for choosing settings).
        seed: selects the episode lists; the same seed and index give the same episode.
        resolution: side of ``head_rgb`` in pixels.
        render: whether observations carry ``head_rgb`` (off for the CPU planner pipeline: it is the slow part).

    Attributes:
        world: the BabyAI level; task: the episode's ``Task``; world_objects: name -> minigrid object.
            All three are privileged (the oracle plans on them); an agent sees only observations.

    Examples:
        >>> env = BabyAIEBEnv("base", render=False)
        >>> obs = env.reset(0)
        >>> obs, reward, done, info = env.step("turn left")
        >>> info["env_feedback"]
        'Last action executed successfully.'
    """

    def __init__(
        self,
        eval_set: str = "base",
        split: str = "eval",
        seed: int = 0,
        resolution: int = 224,
        render: bool = True,
    ) -> None:
        if eval_set not in SUBSETS:
            raise ValueError(f"eval_set={eval_set!r} is not one of {SUBSETS}")
        if split not in SPLITS:
            raise ValueError(f"split={split!r} is not one of {SPLITS}")
        if resolution < 7:
            raise ValueError(f"resolution={resolution!r} must be at least 7 pixels (one per view cell)")
        self.eval_set, self.split, self.seed = eval_set, split, seed
        self.resolution, self.render = resolution, render
        self.number_of_episodes = TRAIN_EPISODES if split == "train" else EVAL_EPISODES
        self.world = BabyAIEBLevel(eval_set)
        self.current_episode_index = -1
        self.language_skill_set: list[str] = []
        self.episode_language_instruction = ""
        self.last_observation: dict[str, Any] = {}
        self.task: Task | None = None
        self.world_objects: dict[str, Any] = {}

    # ---- episodes ----
    @staticmethod
    def action_target(action: str) -> str | None:
        """The object an action names (``"navigate to the red ball"`` → ``"red ball"``), if any: what the
        hindsight label rule (``memctrl.labels``) reads."""
        return parse_skill(action)[1]

    @staticmethod
    def unseen_effect(action: str) -> bool:
        """Whether the action's effect is one no later view shows (passing a door, putting an object down), so
        that memory is its only record: what the ``rule`` gate and the hindsight label rule read."""
        return action.startswith(UNSEEN_EFFECT_SKILLS)

    def reset(self, episode_index: int | None = None) -> dict[str, Any]:
        """Start an episode: ``episode_index``, or the next one in order (wrapping around) when ``None``."""
        if episode_index is None:
            episode_index = (self.current_episode_index + 1) % self.number_of_episodes
        if not 0 <= episode_index < self.number_of_episodes:
            raise ValueError(f"episode_index={episode_index} is not in [0, {self.number_of_episodes})")
        self.current_episode_index = episode_index
        self.world.reset(seed=episode_seed(self.seed, self.eval_set, self.split, episode_index))
        self.task = self.world.task
        self.episode_language_instruction = self.task.text
        self.world_objects = {f"{o.color} {o.type}": o for o in self.world.eb_objects}
        self._skills = self._make_skills()
        self.language_skill_set = list(self._skills)
        self._env_step, self._invalid, self._done = 0, 0, False
        self.last_observation = self._observe()
        return self.last_observation

    def _make_skills(self) -> dict[str, tuple[str, str | None]]:
        names = set(self.world_objects) | set(self.task.instruction.mentioned_names())
        names = sorted(names, key=lambda n: (_TYPE_ORDER[n.split()[1]], n))
        doors = [n for n in names if n.endswith(" door")]
        skills: dict[str, tuple[str, str | None]] = {f"navigate to the {n}": ("navigate", n) for n in names}
        skills |= {f"pick up the {n}": ("pick up", n) for n in names if n.split()[1] in PICKABLE}
        skills["put down the object in hand"] = ("put down", None)
        skills |= {f"open the {n}": ("open", n) for n in doors}
        skills["turn left"], skills["turn right"] = ("turn left", None), ("turn right", None)
        skills |= {f"go through the {n}": ("go through", n) for n in doors}
        return skills

    # ---- stepping ----
    def step(
        self, action: int | str, reasoning: str = "", context: Sequence[dict[str, Any]] | None = None
    ) -> tuple[dict[str, Any], float, bool, dict[str, Any]]:
        """Execute one skill.

        Args:
            action: an id into ``language_skill_set`` or an action name from it.
            reasoning: the agent's reasoning text, logged in ``info``.
            context: the past observation dicts the agent still holds; turns the memory rule on (``None``: off).

        Returns:
            ``(obs, reward, done, info)`` as in EmbodiedBench.
        """
        name, action_id, error = self._read_action(action)
        was_done = self._done
        if was_done:
            error = "The episode is over; call reset() to start the next one."
        else:
            self._env_step += 1
            if error is None:
                error = self._memory_rule(name, context)
            if error is None:
                try:
                    self._execute(self._plan(name))
                except SkillError as skill_error:
                    error = str(skill_error)
            self._invalid += error is not None
            settled = self.task.verifier_status is not None
            self._done = settled or self._env_step >= MAX_STEPS or self._invalid >= MAX_INVALID
        success = self.task.verifier_status == "success"
        reward = 1.0 if success and not was_done else 0.0
        self.last_observation = self._observe()
        info = {
            "task_success": float(success),
            "task_progress": 1.0 if success else float(self.task.progress),
            "last_action_success": float(error is None),
            "env_feedback": SUCCESS_FEEDBACK if error is None else f"Last action is invalid. {error}",
            "instruction": self.episode_language_instruction,
            "env_step": self._env_step,
            "action_id": action_id,
            "action_description": name if name is not None else repr(action),
            "reasoning": reasoning,
        }
        return self.last_observation, reward, self._done, info

    def _read_action(self, action: Any) -> tuple[str | None, int, str | None]:
        n = len(self.language_skill_set)
        if isinstance(action, str):
            if action in self._skills:
                return action, self.language_skill_set.index(action), None
            return (
                None,
                -1,
                f"{action!r} is not an action of this episode; choose one from language_skill_set.",
            )
        if isinstance(action, numbers.Integral) and not isinstance(action, bool | np.bool_):
            if 0 <= int(action) < n:
                return self.language_skill_set[int(action)], int(action), None
            return None, -1, f"Action id {int(action)} is out of range; valid ids are 0 to {n - 1}."
        return None, -1, f"An action is an int id or an action name string, not {type(action).__name__}."

    def _memory_rule(self, name: str, context: Sequence[dict[str, Any]] | None) -> str | None:
        kind, target = self._skills[name]
        if context is None or kind not in ("navigate", "go through"):
            return None
        for obs in (self.last_observation, *context):
            if any(obj["name"] == target for obj in obs["objects"]):
                return None
        return f"You have not seen the {target}; explore to find it."

    def _plan(self, name: str) -> list[int]:
        kind, target = self._skills[name]
        if kind == "turn left":
            return [self.world.actions.left]
        if kind == "turn right":
            return [self.world.actions.right]
        planner = SkillPlanner(self.world, self.world.eb_blocked)
        if kind == "put down":
            return planner.put_down()
        obj = self.world_objects.get(target)
        if obj is None:
            raise SkillError(f"There is no {target} in this world.")
        if obj is self.world.carrying:
            raise SkillError(f"You are holding the {target}.")
        if kind == "navigate":
            return planner.navigate(obj, target)
        if kind == "pick up":
            return planner.pick_up(obj, target)
        if kind == "open":
            return planner.open(obj, target)
        return planner.go_through(obj, target)

    def _execute(self, actions: list[int]) -> None:
        """Run low-level actions through BabyAI's step (and so its verifier); stop when the task is settled."""
        self.world.defer_obs = True
        try:
            for action in actions:
                _, reward, terminated, _, _ = self.world.step(action)
                if terminated:
                    # RoomGridLevel gives a positive reward on success and 0 on a verifier failure.
                    self.task.verifier_status = "success" if reward > 0 else "failure"
                    break
        finally:
            self.world.defer_obs = False

    # ---- observations ----
    def _observe(self) -> dict[str, Any]:
        world = self.world
        grid, vis_mask = world.gen_obs_grid()
        seen = visible_positions(world, vis_mask)
        agent_room = world.room_of(world.agent_pos)
        half = world.agent_view_size // 2
        objects = []
        for obj in world.eb_objects:
            pos = tuple(int(c) for c in obj.cur_pos)
            if obj is world.carrying or pos not in seen:
                continue
            lateral = seen[pos][0] - half
            if obj.type == "door":
                state = "locked" if obj.is_locked else "open" if obj.is_open else "closed"
                room = agent_room if agent_room in obj.rooms else obj.rooms[0]
            else:
                state, room = None, world.room_of(pos)
            objects.append({
                "name": f"{obj.color} {obj.type}", "type": obj.type, "color": obj.color, "state": state,
                "direction": "left" if lateral < 0 else "right" if lateral > 0 else "ahead",
                "distance": manhattan(pos, world.agent_pos), "room": room,
            })  # fmt: skip
        objects.sort(key=lambda o: (o["distance"], o["name"]))
        carrying = f"{world.carrying.color} {world.carrying.type}" if world.carrying else None
        obs = {
            "description": _describe(objects, carrying, agent_room, _HEADINGS[world.agent_dir]),
            "symbolic": grid.encode(vis_mask),
            "objects": objects,
            "carrying": carrying,
            "agent_room": agent_room,
            "env_step": self._env_step,
        }
        if self.render:
            obs["head_rgb"] = self._render()
        return obs

    def _render(self) -> np.ndarray:
        tile = -(-self.resolution // self.world.agent_view_size)  # ceil: render at least at `resolution`
        image = self.world.get_pov_render(tile)
        if image.shape[0] != self.resolution:
            image = np.asarray(
                Image.fromarray(image).resize((self.resolution, self.resolution), Image.BILINEAR)
            )
        return image


def _describe(objects: list[dict], carrying: str | None, room: tuple[int, int], heading: str) -> str:
    parts = []
    for obj in objects:
        where = "ahead" if obj["direction"] == "ahead" else f"on your {obj['direction']}"
        state = f" ({obj['state']})" if obj["state"] else ""
        elsewhere = f" in room {obj['room']}" if obj["room"] != room else ""
        parts.append(f"the {obj['name']}{state} {where}{elsewhere}, {obj['distance']} steps away")
    seen = "You see " + "; ".join(parts) + "." if parts else "You see no objects."
    held = f"You are carrying the {carrying}." if carrying else "Your hands are empty."
    return f"You are in room {room}, facing {heading}. {seen} {held}"
