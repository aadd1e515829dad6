"""``OracleExpert``: BabyAI-EB's privileged expert, the role the paper gives GPT-4o.

It reads the episode's resolved goals (``env.task.goals``: spatial and common-sense references and a
conditional's branch already settled by the world generator) and the true world (``env.world``), and returns
the next skill name. It plays with the memory rule off (``context=None``): it may navigate to what it has not
seen. Routes are planned with Dijkstra on the true map, where a closed door costs extra and a locked one more,
so it opens doors on the way and fetches keys only when no open route exists.
"""

from __future__ import annotations

import heapq
from typing import Any

import numpy as np

from memctrl.envs.babyai.skills import manhattan
from memctrl.envs.babyai.tasks import ResolvedGoal

_CLOSED_COST, _LOCKED_COST = 20, 100  # extra route cost (in cells) of passing a closed / locked door
_STEPS = ((1, 0), (0, 1), (-1, 0), (0, -1))


class OracleExpert:
    """Plans each next skill with full knowledge of the world and the resolved task.

    Args:
        seed: kept for API symmetry with stochastic experts; the oracle itself is deterministic.

    Examples:
        >>> from memctrl.envs.babyai import BabyAIEBEnv
        >>> env, expert = BabyAIEBEnv("base", render=False), OracleExpert()
        >>> obs, done = env.reset(0), False
        >>> expert.reset(env)
        >>> while not done:
        ...     obs, reward, done, info = env.step(expert.act(env))
        >>> info["task_success"]
        1.0
    """

    last_response = ""  # it plans on the true map and writes no response

    def __init__(self, seed: int = 0) -> None:
        self.seed = seed
        self.rng = np.random.default_rng(seed)

    def reset(self, env: Any) -> None:
        """Start an episode (nothing to remember: every decision is planned from the world as it is)."""

    def update(self, info: dict[str, Any]) -> None:
        """A no-op hook: API experts use it to keep their history."""

    def act(self, env: Any) -> str:
        """The next action name for ``env`` (a ``BabyAIEBEnv`` after ``reset``)."""
        task = env.task
        return self._for_goal(env, task.goals[task.current_goal_index])

    def _for_goal(self, env: Any, goal: ResolvedGoal) -> str:
        world, carried = env.world, _carried(env)
        if goal.verb == "go to":
            return self._reach(env, goal.target)
        if goal.verb == "open":
            door = env.world_objects[goal.target]
            if door.is_locked and carried != f"{door.color} key":
                return self._fetch(env, f"{door.color} key")
            return f"open the {goal.target}" if _adjacent(world, door) else self._reach(env, goal.target)
        if goal.verb == "put":
            fixed = env.world_objects[goal.fixed]
            locked = _closed_doors(world, tuple(fixed.cur_pos), locked_only=True)
            if carried == goal.target:
                # A locked door before the fixed object needs its key in hand: set the moved one down first.
                if locked or tuple(int(c) for c in world.front_pos) == tuple(fixed.cur_pos):
                    return "put down the object in hand"
                return self._reach(env, goal.fixed)
            if locked:
                return self._unlock(env, locked[0])
        # "pick up", or "put" before the moved object is in hand.
        return self._fetch(env, goal.target)

    def _unlock(self, env: Any, door: Any) -> str:
        """Make progress towards opening a locked ``door``: fetch its key, go there, open it."""
        if _carried(env) != f"{door.color} key":
            return self._fetch(env, f"{door.color} key")
        return (
            f"open the {door.color} door"
            if _adjacent(env.world, door)
            else self._reach(env, f"{door.color} door")
        )

    def _fetch(self, env: Any, name: str) -> str:
        """Get ``name`` into the hands; whatever is carried is put down only once next to ``name`` (it may be
        the key that opens the way there)."""
        if not _adjacent(env.world, env.world_objects[name]):
            return self._reach(env, name)
        return "put down the object in hand" if _carried(env) is not None else f"pick up the {name}"

    def _reach(self, env: Any, name: str) -> str:
        """Make progress towards standing next to ``name``: navigate there, or open the first closed door."""
        world = env.world
        doors = _closed_doors(world, tuple(env.world_objects[name].cur_pos))
        if not doors:
            return f"navigate to the {name}"
        door = doors[0]
        if door.is_locked and _carried(env) != f"{door.color} key":
            return self._fetch(env, f"{door.color} key")
        return (
            f"open the {door.color} door" if _adjacent(world, door) else f"navigate to the {door.color} door"
        )


def _carried(env: Any) -> str | None:
    obj = env.world.carrying
    return f"{obj.color} {obj.type}" if obj is not None else None


def _adjacent(world: Any, obj: Any) -> bool:
    return manhattan(world.agent_pos, obj.cur_pos) == 1


def _closed_doors(world: Any, target: tuple[int, int], locked_only: bool = False) -> list[Any]:
    """The closed (or only the locked) doors on the cheapest route to a cell next to ``target``, in order."""
    grid = world.grid
    start = tuple(int(c) for c in world.agent_pos)
    goals = {(target[0] + dx, target[1] + dy) for dx, dy in _STEPS}
    best = {start: 0}
    parent: dict[tuple[int, int], tuple[int, int] | None] = {start: None}
    heap = [(0, start)]
    end = None
    while heap:
        cost, cell = heapq.heappop(heap)
        if cost > best[cell]:
            continue
        if cell in goals:
            end = cell
            break
        for dx, dy in _STEPS:
            nxt = (cell[0] + dx, cell[1] + dy)
            if not (0 <= nxt[0] < grid.width and 0 <= nxt[1] < grid.height):
                continue
            obj = grid.get(*nxt)
            if obj is not None and obj.type != "door":
                continue  # walls and objects block; doors are passable at a price
            step = 1
            if obj is not None and not obj.is_open:
                step += _LOCKED_COST if obj.is_locked else _CLOSED_COST
            if cost + step < best.get(nxt, 1 << 30):
                best[nxt], parent[nxt] = cost + step, cell
                heapq.heappush(heap, (cost + step, nxt))
    path = []
    while end is not None:
        path.append(end)
        end = parent[end]
    doors = [grid.get(*cell) for cell in reversed(path)]
    return [
        d
        for d in doors
        if d is not None and d.type == "door" and not d.is_open and (d.is_locked or not locked_only)
    ]
