"""BabyAI-EB's skills: their grammar, their plans as BabyAI low-level actions, and the geometry those need.

A skill name is a kind from ``SKILL_KINDS`` and, for most kinds, the object it names (``parse_skill``).

Every skill is planned here without touching the world (a list of ``minigrid`` ``Actions``, or a
``SkillError`` whose message becomes the env feedback), then executed step by step by the env so that BabyAI's
verifiers see every low-level action. Path planning uses the true map, as EB-Habitat's navigation does; the
memory rule (what the agent may navigate to) is the env's business, not this module's.
"""

from __future__ import annotations

import re
from collections import deque
from collections.abc import Callable

from minigrid.core.actions import Actions
from minigrid.core.constants import DIR_TO_VEC
from minigrid.core.world_object import WorldObj

from memctrl.backbones.prompts import register_skill_rules

PICKABLE = ("ball", "box", "key")
SKILL_KINDS = ("navigate to", "pick up", "put down", "open", "turn left", "turn right", "go through")
# Skills whose effect no later view shows (a door passed, an object put down): memory is their only record.
UNSEEN_EFFECT_SKILLS = ("go through the ", "put down")
_SKILL = re.compile(r"^(" + "|".join(SKILL_KINDS) + r")(?: the (\w+ \w+)| the object in hand)?$")
_DIRS = [tuple(int(c) for c in v) for v in DIR_TO_VEC]  # minigrid order: 0 east, 1 south, 2 west, 3 north

# What the full prompt says about each skill (its "Action Descriptions and Validity Rules", memctrl.backbones.prompts).
SKILL_RULES: dict[tuple[str, ...], str] = {
    (
        "navigate to",
    ): "Navigate to: go next to the named object or place. Only valid if it is in the scene; in some "
    "worlds you must also know where it is: it is in your current view or in an observation you remember.",
    (
        "pick up",
    ): "Pick up: pick up the named object. Only valid if you are next to it, your hands are empty, and "
    "it is not inside a closed receptacle.",
    (
        "put down",
    ): "Put down: put the object in hand down next to you or into the receptacle you are at. Only "
    "valid while holding an object.",
    (
        "open",
    ): "Open: open the named door or receptacle. Only valid if it is closed and you are next to it; a "
    "locked door opens only while you carry a key of its colour.",
    (
        "go through",
    ): "Go through: walk through the named door into the next room. Only valid if the door is open "
    "and you are next to it.",
    (
        "turn left",
        "turn right",
    ): "Turn left / Turn right: turn in place by 90 degrees to look in another direction.",
}
register_skill_rules("babyai_eb", SKILL_RULES)


def parse_skill(action: str | None) -> tuple[str | None, str | None]:
    """``(kind, target)`` of a BabyAI-EB skill name (``"go through the red door"`` → ``("go through", "red
    door")``, ``"put down the object in hand"`` → ``("put down", None)``); ``(None, None)`` for no action or any
    other text."""
    match = _SKILL.match(action or "")
    return (match.group(1), match.group(2)) if match else (None, None)


class SkillError(Exception):
    """The skill is invalid now; ``str(error)`` says why (it becomes ``env_feedback``)."""


def manhattan(a, b) -> int:
    return abs(int(a[0]) - int(b[0])) + abs(int(a[1]) - int(b[1]))


def door_fronts(door_pos: tuple[int, int], vertical_wall: bool) -> tuple[tuple[int, int], tuple[int, int]]:
    """The cells on either side of a door, the ones passed through it (kept free so no door gets blocked)."""
    x, y = door_pos
    return ((x - 1, y), (x + 1, y)) if vertical_wall else ((x, y - 1), (x, y + 1))


def visible_positions(env, vis_mask=None) -> dict[tuple[int, int], tuple[int, int]]:
    """World cell -> view cell ``(vx, vy)`` for every cell the agent sees (walls and closed doors occlude).

    The view is minigrid's egocentric 7×7 grid: ``vx`` grows left to right, ``vy`` from far (0) to the agent's
    row (6); the agent sits at ``(3, 6)``. ``vis_mask`` is ``env.gen_obs_grid()[1]`` when the caller has it.
    """
    if vis_mask is None:
        _, vis_mask = env.gen_obs_grid()
    size = env.agent_view_size
    ax, ay = (int(c) for c in env.agent_pos)
    fx, fy = _DIRS[env.agent_dir]
    rx, ry = -fy, fx  # minigrid's right_vec
    out = {}
    for vx in range(size):
        for vy in range(size):
            if vis_mask[vx, vy]:
                lateral, forward = vx - size // 2, size - 1 - vy
                out[(ax + fx * forward + rx * lateral, ay + fy * forward + ry * lateral)] = (vx, vy)
    return out


class SkillPlanner:
    """Plans skills on one world snapshot (the free-cell map is computed once per skill)."""

    def __init__(self, env, blocked: frozenset[tuple[int, int]] = frozenset()):
        self.env = env
        grid = env.grid
        self.width, self.height = grid.width, grid.height
        # free[y * W + x]: the agent may stand there (empty floor or an open door).
        self.free = bytearray(
            1 if cell is None or (cell.type == "door" and cell.is_open) else 0 for cell in grid.grid
        )
        # Cells where nothing may be put down: in front of / behind doors, so that no passage gets blocked.
        self.blocked = blocked

    def is_free(self, x: int, y: int) -> bool:
        return 0 <= x < self.width and 0 <= y < self.height and self.free[y * self.width + x] == 1

    def droppable(self, pos: tuple[int, int], stand: tuple[int, int]) -> bool:
        """Whether something may be put down at ``pos`` by an agent standing at ``stand``."""
        x, y = pos
        if not (self.is_free(x, y) and self.env.grid.get(x, y) is None and pos not in self.blocked):
            return False
        return self.keeps_reachable(pos, stand)

    def keeps_reachable(self, pos: tuple[int, int], stand: tuple[int, int]) -> bool:
        """BabyAI's ``check_objs_reachable`` with ``pos`` occupied: a put-down must never wall an object in."""
        grid, width = self.env.grid, self.width
        reached, stack = {stand}, [stand]
        while stack:
            x, y = stack.pop()
            for nxt in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)):
                if nxt in reached or nxt == pos or not (0 <= nxt[0] < width and 0 <= nxt[1] < self.height):
                    continue
                cell = grid.get(*nxt)
                if cell is None or cell.type == "door":  # doors count as passable, open or not
                    reached.add(nxt)
                    stack.append(nxt)
        for obj in self.env.eb_objects:
            if obj is self.env.carrying:
                continue
            x, y = (int(c) for c in obj.cur_pos)
            if not any(n in reached for n in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1))):
                return False
        return True

    def search(self, goal: Callable[[int, int, int], bool], max_depth: int = 10_000) -> list[int] | None:
        """Shortest low-level action list (left/right/forward) to a pose ``(x, y, dir)`` with ``goal`` true."""
        ax, ay = (int(c) for c in self.env.agent_pos)
        start = (ax, ay, int(self.env.agent_dir))
        if goal(*start):
            return []
        parent: dict[tuple[int, int, int], tuple[tuple[int, int, int], int] | None] = {start: None}
        frontier = deque([(start, 0)])
        while frontier:
            (x, y, d), depth = frontier.popleft()
            if depth >= max_depth:
                continue
            dx, dy = _DIRS[d]
            moves = [((x, y, (d - 1) % 4), Actions.left), ((x, y, (d + 1) % 4), Actions.right)]
            if self.is_free(x + dx, y + dy):
                moves.append(((x + dx, y + dy, d), Actions.forward))
            for pose, action in moves:
                if pose in parent:
                    continue
                parent[pose] = ((x, y, d), action)
                if goal(*pose):
                    actions = []
                    while parent[pose] is not None:
                        pose, action = parent[pose]
                        actions.append(action)
                    return actions[::-1]
                frontier.append((pose, depth + 1))
        return None

    def face(self, pos: tuple[int, int]) -> list[int] | None:
        """Turns that make the agent face an adjacent cell ``pos``; ``None`` when it is not adjacent."""
        if manhattan(self.env.agent_pos, pos) != 1:
            return None
        want = _DIRS.index(
            (int(pos[0]) - int(self.env.agent_pos[0]), int(pos[1]) - int(self.env.agent_pos[1]))
        )
        turns = (want - int(self.env.agent_dir)) % 4
        return [Actions.right] * turns if turns <= 2 else [Actions.left]

    # ---- one method per skill; each returns the low-level actions or raises SkillError ----

    def navigate(self, obj: WorldObj, name: str) -> list[int]:
        target = tuple(int(c) for c in obj.cur_pos)
        plan = self.search(lambda x, y, d: (x + _DIRS[d][0], y + _DIRS[d][1]) == target)
        if plan is None:
            raise SkillError(f"The {name} cannot be reached from here; a closed door is in the way.")
        # `done` is minigrid's no-op: already there, the verifiers still get to see the agent facing the target.
        return plan or [Actions.done]

    def pick_up(self, obj: WorldObj, name: str) -> list[int]:
        if self.env.carrying is not None:
            raise SkillError(f"Your hands are full; put down the {_name(self.env.carrying)} first.")
        turns = self.face(obj.cur_pos)
        if turns is None:
            raise SkillError(f"The {name} is out of reach; navigate to it first.")
        return turns + [Actions.pickup]

    def put_down(self) -> list[int]:
        carried = self.env.carrying
        if carried is None:
            raise SkillError("You are not holding anything.")
        front = tuple(int(c) for c in self.env.front_pos)
        if self.droppable(front, tuple(int(c) for c in self.env.agent_pos)):
            return [Actions.drop]
        cell = self.env.grid.get(*front)
        # Facing an object (after navigating to it), put the carried one next to it, as EmbodiedBench's "put
        # down" places on the receptacle last navigated to; otherwise, or when no cell next to it will do, into
        # the nearest free cell (the hands get free either way).
        anchor = front if cell is not None and cell.type in PICKABLE else None
        for near in ((anchor,) if anchor else ()) + (None,):

            def goal(x: int, y: int, d: int, near=near) -> bool:
                cell = (x + _DIRS[d][0], y + _DIRS[d][1])
                return (near is None or manhattan(cell, near) == 1) and self.droppable(cell, (x, y))

            plan = self.search(goal, max_depth=12)
            if plan is not None:
                return plan + [Actions.drop]
        raise SkillError(f"There is no free cell nearby to put the {_name(carried)} down.")

    def open(self, door: WorldObj, name: str) -> list[int]:
        if door.is_open:
            raise SkillError(f"The {name} is already open.")
        turns = self.face(door.cur_pos)
        if turns is None:
            raise SkillError(f"The {name} is out of reach; navigate to it first.")
        carried = self.env.carrying
        if door.is_locked and not (
            carried is not None and carried.type == "key" and carried.color == door.color
        ):
            raise SkillError(f"The {name} is locked; you need to carry the {door.color} key to open it.")
        return turns + [Actions.toggle]

    def go_through(self, door: WorldObj, name: str) -> list[int]:
        if not door.is_open:
            raise SkillError(f"The {name} is closed; open it first.")
        pos = tuple(int(c) for c in door.cur_pos)
        plan = self.search(lambda x, y, d: (x, y) == pos)
        if plan is None:
            raise SkillError(f"The {name} cannot be reached from here; a closed door is in the way.")
        # Standing in the doorway, the agent faces the way it came in; one more step lands on the other side.
        x, y = pos
        d = _final_dir(int(self.env.agent_dir), plan)
        beyond = (x + _DIRS[d][0], y + _DIRS[d][1])
        if not self.is_free(*beyond):
            raise SkillError(f"Something blocks the way behind the {name}.")
        return plan + [Actions.forward]


def _final_dir(direction: int, plan: list[int]) -> int:
    for action in plan:
        if action == Actions.left:
            direction = (direction - 1) % 4
        elif action == Actions.right:
            direction = (direction + 1) % 4
    return direction


def _name(obj: WorldObj) -> str:
    return f"{obj.color} {obj.type}"
