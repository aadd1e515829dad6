"""World and task generators for BabyAI-EB's five subsets, on BabyAI's ``RoomGrid`` (2×2 rooms, 5×5 inside).

Every world: 3 or 4 doors of distinct colours between the four rooms (a path of rooms when a door is locked,
so that the locked room is reachable only through it), each unlocked door open or closed at random, the key of
a locked door outside the locked room, the task's objects and 2-5 distractors, all with a unique colour+type.
Cells in front of and behind doors stay empty (so no passage is ever blocked) and every object is reachable
(BabyAI's ``check_objs_reachable``). Targets start out of view; what is needed later is usually seen earlier
(the key for a locked door, the put-next target, the starting view for spatial tasks), so memory matters.

A generator raises ``Reject`` to have the world sampled again (BabyAI's rejection sampling).
"""

from __future__ import annotations

from collections.abc import Callable

from minigrid.core.constants import COLOR_NAMES
from minigrid.core.world_object import Ball, Box, Door, Key, WorldObj
from minigrid.envs.babyai.core.verifier import ObjDesc

from memctrl.envs.babyai.instructions import (
    NOTE_TEMPLATES,
    OBJECT_TYPES,
    FitsKey,
    ForPurpose,
    Goal,
    Instruction,
    It,
    Named,
    Note,
    OpensDoor,
    SameRoomAs,
    StartRoom,
    StartSide,
)
from memctrl.envs.babyai.skills import door_fronts, manhattan, visible_positions
from memctrl.envs.babyai.tasks import ConditionalInstr, ResolvedGoal, SequenceInstr, Task, leaf_instr

ROOMS = ((0, 0), (1, 0), (0, 1), (1, 1))
# (room, wall index) of the four walls between rooms in a 2×2 RoomGrid; wall index 0 = east, 1 = south.
WALLS = (((0, 0), 0), ((0, 0), 1), ((1, 0), 1), ((0, 1), 0))
_CLASSES = {"ball": Ball, "box": Box, "key": Key}


class Reject(Exception):
    """Sample the world again."""


def named(obj: WorldObj) -> Named:
    return Named(obj.color, obj.type)


class WorldBuilder:
    """Places doors, the agent and unique objects in a freshly generated ``RoomGrid`` (``env``)."""

    def __init__(self, env):
        self.env = env
        self.used: set[tuple[str, str]] = set()  # (color, type) of every object, to keep names unique
        self.forbidden: set[tuple[str, str]] = set()  # names that must not exist (a false condition)
        self.forbidden_types: set[str] = set()  # types distractors must avoid (a unique box, a spatial type)
        self.doors: list[Door] = []
        self.objects: list[WorldObj] = []
        self.locked_door: Door | None = None
        self.locked_room: tuple[int, int] | None = None
        self.start_room: tuple[int, int] | None = None
        self.blocked: set[tuple[int, int]] = set()

    # ---- randomness, all from the env's seeded generator ----
    def rand(self) -> float:
        return float(self.env.np_random.random())

    def choice(self, seq):
        seq = list(seq)
        if not seq:
            raise Reject("nothing to choose from")
        return seq[int(self.env.np_random.integers(len(seq)))]

    def randint(self, low: int, high: int) -> int:
        return int(self.env.np_random.integers(low, high + 1))

    # ---- layout ----
    def build_doors(self, lock: bool, tree: bool = False, p_open: float = 0.4) -> None:
        """3 or 4 doors of distinct colours; 3 (the rooms form a path) with ``tree`` or ``lock``."""
        walls = list(WALLS)
        self._center_door_positions()
        if lock or tree or self.rand() < 0.5:
            walls.pop(int(self.env.np_random.integers(len(walls))))  # 3 doors: the rooms form a path
        colors = list(self.env.np_random.permutation(COLOR_NAMES))[: len(walls)]
        degree = {room: 0 for room in ROOMS}
        for ((i, j), idx), color in zip(walls, colors, strict=True):
            door, pos = self.env.add_door(i, j, idx, str(color), locked=False)
            door.is_open = self.rand() < p_open
            door.rooms = ((i, j), (i + 1, j) if idx == 0 else (i, j + 1))
            self.blocked.update(door_fronts(pos, vertical_wall=idx == 0))
            self.doors.append(door)
            for room in door.rooms:
                degree[room] += 1
        if lock:
            self.locked_room = self.choice(room for room in ROOMS if degree[room] == 1)
            self.locked_door = next(d for d in self.doors if self.locked_room in d.rooms)
            self.locked_door.is_locked, self.locked_door.is_open = True, False

    def _center_door_positions(self) -> None:
        # RoomGrid draws a door anywhere along its wall; keeping it to the middle three cells puts the whole
        # room in view of an agent that has just come through any door and faces in, and every door of a room
        # in view of any cell of that room for one of the four headings: exploring by skills always works.
        for (i, j), idx in WALLS:
            room = self.env.get_room(i, j)
            neighbor = room.neighbors[idx]
            x, y = room.top
            offset = self.randint(2, room.size[0] - 3)
            if idx == 0:
                room.door_pos[0] = neighbor.door_pos[2] = (x + room.size[0] - 1, y + offset)
            else:
                room.door_pos[1] = neighbor.door_pos[3] = (x + offset, y + room.size[1] - 1)

    def place_agent(self) -> None:
        i, j = self.choice(room for room in ROOMS if room != self.locked_room)
        self.env.place_agent(i, j)
        self.start_room = (i, j)

    def other_room(self, *exclude: tuple[int, int] | None) -> tuple[int, int]:
        """A random room other than the start room and ``exclude``."""
        return self.choice(r for r in ROOMS if r != self.start_room and r not in exclude)

    def open_room(self, *exclude: tuple[int, int] | None) -> tuple[int, int]:
        """A random room not behind the locked door, other than ``exclude``."""
        return self.choice(r for r in ROOMS if r != self.locked_room and r not in exclude)

    def closed_door(self) -> Door:
        """A random unlocked door, made closed (an "open" goal needs one)."""
        door = self.choice(d for d in self.doors if not d.is_locked)
        door.is_open = False
        return door

    def leaf(self) -> tuple[Door, tuple[int, int]]:
        """A room other than the start room with a single door (call after ``build_doors(tree=True)``), and
        that door: no route between the other rooms passes it, so nothing but a goal naming it opens it."""
        if self.locked_door is not None:
            return self.locked_door, self.locked_room
        leaves = [r for r in ROOMS if r != self.start_room and sum(r in d.rooms for d in self.doors) == 1]
        room = self.choice(leaves)
        return next(d for d in self.doors if room in d.rooms), room

    # ---- objects ----
    def _fresh_color(self, type_: str) -> str:
        taken = self.used | self.forbidden
        return self.choice(c for c in COLOR_NAMES if (c, type_) not in taken)

    def add(
        self,
        type_: str,
        color: str | None = None,
        room: tuple[int, int] | None = None,
        cell: tuple[int, int] | None = None,
    ) -> WorldObj:
        """Add a new uniquely named object at ``cell``, or at a free cell of ``room`` (default: any room)."""
        color = color or self._fresh_color(type_)
        if (color, type_) in self.used or (color, type_) in self.forbidden:
            raise Reject(f"{color} {type_} already used")
        obj = _CLASSES[type_](color)
        if cell is not None:
            self.env.put_obj(obj, *cell)
        else:
            room = room or self.choice(ROOMS)
            r = self.env.get_room(*room)
            try:
                self.env.place_obj(obj, r.top, r.size, reject_fn=self._reject_cell, max_tries=200)
            except RecursionError as error:
                raise Reject(str(error)) from error
        self.used.add((color, type_))
        self.objects.append(obj)
        return obj

    def _reject_cell(self, env, pos) -> bool:
        return tuple(pos) in self.blocked or manhattan(pos, env.agent_pos) < 2

    def add_key_for_lock(self) -> Key | None:
        """The locked door's key, somewhere outside the locked room (so every world is solvable)."""
        if self.locked_door is None:
            return None
        return self.add("key", self.locked_door.color, room=self.open_room())

    def distractors(self, n: int) -> list[WorldObj]:
        types = [t for t in OBJECT_TYPES if t not in self.forbidden_types]
        return [self.add(self.choice(types)) for _ in range(n)]

    def free_view_cells(self, side: str | None = None) -> list[tuple[int, int]]:
        """Empty cells of the start room visible from the start pose (``side``: left or right of the agent)."""
        room = self.env.get_room(*self.start_room)
        cells = []
        for pos, (vx, _) in visible_positions(self.env).items():
            lateral = vx - self.env.agent_view_size // 2
            if side == "left" and lateral >= 0 or side == "right" and lateral <= 0:
                continue
            inside = room.pos_inside(*pos) and 0 < pos[0] - room.top[0] < room.size[0] - 1
            inside = inside and 0 < pos[1] - room.top[1] < room.size[1] - 1
            if inside and self.env.grid.get(*pos) is None and not self._reject_cell(self.env, pos):
                cells.append(pos)
        return sorted(cells)

    def finish(self, hidden: list[WorldObj]) -> None:
        """Reject the world if a target in ``hidden`` is visible at the start or an object is unreachable."""
        seen = visible_positions(self.env)
        if any(tuple(obj.cur_pos) in seen for obj in hidden):
            raise Reject("target visible at the start")
        if not self.env.check_objs_reachable(raise_exc=False):
            raise Reject("unreachable object")
        self.env.eb_objects = self.objects + self.doors
        self.env.eb_blocked = frozenset(self.blocked)


def _task(goals: list[Goal], resolved: list[ResolvedGoal], instrs: list | None = None) -> Task:
    verifier = SequenceInstr(instrs or [leaf_instr(g) for g in resolved])
    return Task(Instruction(tuple(goals)), tuple(resolved), verifier)


def _single(verb: str, ref, target: WorldObj, fixed: WorldObj | None = None) -> Task:
    """A one-goal task on ``target`` (referred to as ``ref``)."""
    goal = Goal(verb, ref, named(fixed) if fixed else None)
    return _task([goal], [ResolvedGoal(verb, named(target).name, named(fixed).name if fixed else None)])


def _gen_base(b: WorldBuilder) -> tuple[Task, list[WorldObj]]:
    kind = b.choice(["pick up", "go to", "open", "put"])
    b.build_doors(lock=b.rand() < 0.5)
    b.place_agent()
    b.add_key_for_lock()
    if kind == "open":
        target = b.locked_door or b.closed_door()
        task = _single("open", named(target), target)
    elif kind == "put":
        # The fixed object is often in the start room: seen first, needed only once the moved one is in hand.
        fixed_room = b.start_room if b.rand() < 0.5 else b.open_room()
        fixed = b.add(b.choice(OBJECT_TYPES), room=fixed_room)
        target = b.add(b.choice(OBJECT_TYPES), room=b.locked_room or b.other_room(fixed_room))
        task = _single("put", named(target), target, fixed)
    else:
        target = b.add(b.choice(OBJECT_TYPES), room=b.locked_room or b.other_room())
        task = _single(kind, named(target), target)
    b.distractors(b.randint(3, 5))
    return task, [target]


def _gen_common_sense(b: WorldBuilder) -> tuple[Task, list[WorldObj]]:
    kind = b.choice(["opens", "fits", "store", "throw"])
    b.build_doors(lock=b.rand() < 0.6)
    b.place_agent()
    key = b.add_key_for_lock()
    if kind == "opens":
        door = b.locked_door or b.choice(b.doors)
        target = key or b.add("key", door.color, room=b.other_room())
        task = _single(b.choice(["pick up", "go to"]), OpensDoor(door.color), target)
    elif kind == "fits":
        target = b.locked_door or b.closed_door()
        if key is None:  # the key the reference names must exist
            b.add("key", target.color, room=b.open_room())
        task = _single("open", FitsKey(target.color), target)
    else:
        type_ = "box" if kind == "store" else "ball"
        b.forbidden_types.add(type_)  # the purpose must single out one object
        target = b.add(type_, room=b.locked_room or b.other_room())
        task = _single(b.choice(["pick up", "go to"]), ForPurpose(type_), target)
    b.distractors(b.randint(3, 5))
    return task, [target]


def _gen_complex_instruction(b: WorldBuilder) -> tuple[Task, list[WorldObj]]:
    b.build_doors(lock=b.rand() < 0.3)
    b.place_agent()
    b.add_key_for_lock()
    holds = b.rand() < 0.5
    cond_type = b.choice(OBJECT_TYPES)
    cond_color = b._fresh_color(cond_type)
    hidden = []
    if holds:
        hidden.append(b.add(cond_type, cond_color, room=b.open_room()))
    else:
        b.forbidden.add((cond_color, cond_type))  # the condition is false: no such object anywhere
    then_obj = b.add(b.choice(OBJECT_TYPES), room=b.other_room())
    else_obj = b.add(b.choice(OBJECT_TYPES), room=b.other_room())
    note_obj = b.choice(b.distractors(b.randint(2, 4)))  # the distracting detail names a distractor
    note = Note(b.randint(0, len(NOTE_TEMPLATES) - 1), named(note_obj)) if b.rand() < 0.8 else None
    then_goal = ResolvedGoal("pick up", named(then_obj).name)
    else_goal = ResolvedGoal("pick up", named(else_obj).name)
    chosen, other = (then_goal, else_goal) if holds else (else_goal, then_goal)
    then_goals, else_goals = (Goal("pick up", named(then_obj)),), (Goal("pick up", named(else_obj)),)
    instruction = Instruction(then_goals, Named(cond_color, cond_type), else_goals, note)
    verifier = ConditionalInstr(SequenceInstr([leaf_instr(chosen)]), SequenceInstr([leaf_instr(other)]))
    task = Task(instruction, (chosen,), verifier, other_goals=(other,), condition_holds=holds)
    return task, hidden + [then_obj, else_obj]


def _gen_spatial(b: WorldBuilder) -> tuple[Task, list[WorldObj]]:
    kind = b.choice(["start_side", "same_room", "start_room"])
    b.build_doors(lock=b.rand() < 0.2)
    b.place_agent()
    key = b.add_key_for_lock()
    # The two candidates below are the only objects of their type (so not keys when a lock's key exists).
    type_ = b.choice(t for t in OBJECT_TYPES if not (key and t == "key"))
    b.forbidden_types.add(type_)
    verb = b.choice(["pick up", "go to"])
    if kind == "start_side":
        # Two candidates in the start view, one on each side; BabyAI's ObjDesc(loc=side) verifies the choice.
        side = b.choice(["left", "right"])
        left = b.add(type_, cell=b.choice(b.free_view_cells("left")))
        right = b.add(type_, cell=b.choice(b.free_view_cells("right")))
        target = left if side == "left" else right
        ref, desc = StartSide(type_, side), ObjDesc(type_, loc=side)
        if desc.find_matching_objs(b.env)[0] != [target]:
            raise Reject("the side does not single out one object")
    elif kind == "same_room":
        room = b.open_room()
        target = b.add(type_, room=room)
        b.add(type_, room=b.choice(r for r in ROOMS if r != room))
        anchor = b.add(b.choice(t for t in OBJECT_TYPES if t != type_), room=room)
        ref, desc = SameRoomAs(type_, named(anchor)), None
    else:
        target = b.add(type_, room=b.start_room)
        b.add(type_, room=b.other_room())
        ref, desc = StartRoom(type_), None
    # A first goal away from the referent, so it must be remembered (or found again) afterwards.
    if b.rand() < 0.6:
        first = b.add(b.choice(t for t in OBJECT_TYPES if t != type_), room=b.other_room())
        first_goal, first_resolved = Goal("go to", named(first)), ResolvedGoal("go to", named(first).name)
    else:
        first = b.locked_door or b.closed_door()
        first_goal, first_resolved = Goal("open", named(first)), ResolvedGoal("open", named(first).name)
    b.distractors(b.randint(2, 4))
    resolved = [first_resolved, ResolvedGoal(verb, named(target).name)]
    instrs = [leaf_instr(first_resolved), leaf_instr(resolved[1], desc)]
    return _task([first_goal, Goal(verb, ref)], resolved, instrs), [first]


def _gen_long_horizon(b: WorldBuilder) -> tuple[Task, list[WorldObj]]:
    template = b.choice(["pick_put_open", "go_pick_put", "open_pick_go", "pick_put_pick_put"])
    b.build_doors(lock=b.rand() < 0.35, tree=template == "pick_put_open")
    b.place_agent()
    b.add_key_for_lock()

    def obj(room=None) -> WorldObj:
        return b.add(b.choice(OBJECT_TYPES), room=room or b.choice(ROOMS))

    steps: list[tuple[str, WorldObj, WorldObj | None]]
    if template == "pick_put_open":
        # The door to open last leads to a leaf room that the first goals never need to pass through.
        door, leaf = b.leaf()
        door.is_open = False
        a, c = obj(b.other_room(leaf)), obj(b.choice(r for r in ROOMS if r != leaf))
        steps = [("pick up", a, None), ("put", a, c), ("open", door, None)]
    elif template == "go_pick_put":
        a, m, c = obj(b.other_room()), obj(), obj()
        steps = [("go to", a, None), ("pick up", m, None), ("put", m, c)]
    elif template == "open_pick_go":
        door = b.locked_door or b.closed_door()
        steps = [("open", door, None), ("pick up", obj(), None), ("go to", obj(), None)]
    else:
        a, c, m, e = obj(b.other_room()), obj(), obj(), obj()
        steps = [("pick up", a, None), ("put", a, c), ("pick up", m, None), ("put", m, e)]
    b.distractors(b.randint(2, 4))
    goals, resolved = [], []
    for k, (verb, target, fixed) in enumerate(steps):
        # "put it next to ..." when the previous goal picked the object up (the brief's phrasing).
        ref = It() if verb == "put" and k > 0 and steps[k - 1][1] is target else named(target)
        goals.append(Goal(verb, ref, named(fixed) if fixed else None))
        resolved.append(ResolvedGoal(verb, named(target).name, named(fixed).name if fixed else None))
    return _task(goals, resolved), [steps[0][1]]


GENERATORS: dict[str, Callable[[WorldBuilder], tuple[Task, list[WorldObj]]]] = {
    "base": _gen_base,
    "common_sense": _gen_common_sense,
    "complex_instruction": _gen_complex_instruction,
    "spatial": _gen_spatial,
    "long_horizon": _gen_long_horizon,
}


def generate(env, subset: str) -> Task:
    """Build one world for ``subset`` in ``env`` (a ``RoomGrid`` whose rooms were just laid out).

    Raises:
        Reject: when the sample breaks a rule; the caller lays out the rooms again and retries.
    """
    builder = WorldBuilder(env)
    task, hidden = GENERATORS[subset](builder)
    builder.finish(hidden)
    for goal in task.goals:
        if goal.verb != "put":
            continue
        instr = leaf_instr(goal)
        instr.reset_verifier(env)
        if instr.objs_next():
            raise Reject("objects already next to each other")
        # One free neighbour to stand on and another to put the moved object on.
        x, y = (int(c) for c in instr.desc_fixed.obj_poss[0])
        around = ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1))
        if sum(env.grid.get(*p) is None and p not in builder.blocked for p in around) < 2:
            raise Reject("no room next to the put-next target")
    return task
