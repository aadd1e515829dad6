"""BabyAI-EB: the oracle solves every subset, episodes are deterministic, skills follow their validity rules,
the memory rule gates navigation, conditional and spatial instructions resolve to the right target, bad input
is an invalid action, and the instruction grammar round-trips."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from minigrid.core.constants import COLOR_NAMES
from minigrid.envs.babyai.core.verifier import GoToInstr, OpenInstr, PickupInstr, PutNextInstr

from memctrl.envs.babyai import SUBSETS, BabyAIEBEnv, OracleExpert
from memctrl.envs.babyai.env import EVAL_EPISODES, MAX_INVALID, MAX_STEPS, SUCCESS_FEEDBACK, episode_seed
from memctrl.envs.babyai.instructions import (
    NOTE_TEMPLATES,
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
    parse_instruction,
    render_instruction,
)
from memctrl.envs.babyai.skills import manhattan

INVALID = "Last action is invalid. "


def play_oracle(env: BabyAIEBEnv, index: int) -> dict:
    env.reset(index)
    expert, done = OracleExpert(), False
    expert.reset(env)
    while not done:
        _, _, done, info = env.step(expert.act(env))
        expert.update(info)
    return info


def find_episode(subset: str, predicate, split: str = "eval") -> BabyAIEBEnv:
    env = BabyAIEBEnv(subset, split=split, render=False)
    for index in range(env.number_of_episodes):
        env.reset(index)
        if predicate(env):
            return env
    raise AssertionError("no episode matches")


def door_of(env: BabyAIEBEnv, locked: bool):
    return next((o for o in env.world_objects.values() if o.type == "door" and o.is_locked == locked), None)


# ---- construction, episodes, determinism ----


def test_subsets_and_bad_arguments():
    assert SUBSETS == ("base", "common_sense", "complex_instruction", "spatial", "long_horizon")
    with pytest.raises(ValueError, match="long_horizon"):
        BabyAIEBEnv("visual_appearance")
    with pytest.raises(ValueError, match="'eval', 'train', 'val'"):
        BabyAIEBEnv("base", split="test")


def test_episode_counts_disjoint_seed_ranges_and_order_wrap_around():
    assert BabyAIEBEnv("base", render=False).number_of_episodes == EVAL_EPISODES >= 50
    train = BabyAIEBEnv("base", split="train", render=False)
    assert train.number_of_episodes >= 1000
    for seed in (0, 1):
        evals = {episode_seed(seed, s, "eval", i) for s in SUBSETS for i in range(EVAL_EPISODES)}
        trains = {episode_seed(seed, s, "train", i) for s in SUBSETS for i in range(train.number_of_episodes)}
        vals = {episode_seed(seed, s, "val", i) for s in SUBSETS for i in range(EVAL_EPISODES)}
        assert not evals & trains and len(evals) == len(SUBSETS) * EVAL_EPISODES
        assert not vals & (evals | trains) and len(vals) == len(evals)
    # The eval and train seeds are those from before the val split was added: results stay comparable.
    assert episode_seed(0, "base", "eval", 3) == 3 and episode_seed(0, "base", "train", 3) == 1_000_003
    assert episode_seed(1, "spatial", "eval", 0) == 16_000_000
    val = BabyAIEBEnv("base", split="val", render=False)
    assert val.number_of_episodes == EVAL_EPISODES
    val.reset(0)
    evaluation = BabyAIEBEnv("base", render=False)
    evaluation.reset(0)
    assert val.episode_language_instruction != evaluation.episode_language_instruction or (
        val.last_observation["description"] != evaluation.last_observation["description"]
    )  # another world
    env = BabyAIEBEnv("spatial", render=False)
    assert [env.reset() is not None and env.current_episode_index for _ in range(3)] == [0, 1, 2]
    env.reset(EVAL_EPISODES - 1)
    env.reset()
    assert env.current_episode_index == 0


@pytest.mark.parametrize("subset", SUBSETS)
def test_oracle_solves_eval_episodes(subset):
    env = BabyAIEBEnv(subset, render=False)
    env.reset(0)
    # Success is BabyAI's verdict: its leaf verifiers, sequenced (or branched) over every low-level action.
    verifier = env.task.verifier.chosen if subset == "complex_instruction" else env.task.verifier
    assert all(isinstance(i, GoToInstr | PickupInstr | OpenInstr | PutNextInstr) for i in verifier.instrs)
    results = [play_oracle(env, i) for i in range(env.number_of_episodes)]
    assert np.mean([r["task_success"] for r in results]) >= 0.9
    assert all(r["env_step"] <= MAX_STEPS for r in results)


def test_same_seed_and_index_give_the_same_episode_images_included():
    a, b = (
        BabyAIEBEnv("long_horizon", seed=3, resolution=64),
        BabyAIEBEnv("long_horizon", seed=3, resolution=64),
    )
    for index in (4, 0, 4):
        obs_a, obs_b = a.reset(index), b.reset(index)
        assert a.episode_language_instruction == b.episode_language_instruction
        assert a.language_skill_set == b.language_skill_set
        assert obs_a["objects"] == obs_b["objects"] and obs_a["description"] == obs_b["description"]
        np.testing.assert_array_equal(obs_a["head_rgb"], obs_b["head_rgb"])
        step_a, step_b = a.step("turn left")[0], b.step("turn left")[0]
        np.testing.assert_array_equal(step_a["head_rgb"], step_b["head_rgb"])
    other_seed, train = (
        BabyAIEBEnv("long_horizon", seed=4, render=False),
        BabyAIEBEnv("long_horizon", split="train"),
    )
    texts = {a.reset(k) and a.episode_language_instruction for k in range(10)}
    assert texts != {other_seed.reset(k) and other_seed.episode_language_instruction for k in range(10)}
    assert texts != {train.reset(k) and train.episode_language_instruction for k in range(10)}


# ---- observations ----


@pytest.mark.parametrize("subset", SUBSETS)
def test_observation_contract(subset):
    env = BabyAIEBEnv(subset, resolution=96)
    obs = env.reset(1)
    assert env.last_observation is obs and obs["env_step"] == 0
    assert obs["head_rgb"].shape == (96, 96, 3) and obs["head_rgb"].dtype == np.uint8
    assert obs["symbolic"].shape == (7, 7, 3) and obs["symbolic"].dtype == np.uint8
    assert obs["carrying"] is None and obs["agent_room"] in {(0, 0), (1, 0), (0, 1), (1, 1)}
    assert "You are in room" in obs["description"] and "Your hands are empty." in obs["description"]
    for obj in obs["objects"]:
        assert set(obj) == {"name", "type", "color", "state", "direction", "distance", "room"}
        assert obj["name"] == f"{obj['color']} {obj['type']}" and obj["name"] in obs["description"]
        assert obj["direction"] in ("left", "ahead", "right") and obj["distance"] >= 1
        assert (obj["state"] in ("open", "closed", "locked")) == (obj["type"] == "door")
    names = list(env.world_objects)
    assert len(names) == len(set(names))  # every object and door has a unique colour+type
    obs, _, _, info = env.step("turn right")
    assert obs["env_step"] == 1 == info["env_step"] and env.last_observation is obs
    assert "head_rgb" not in BabyAIEBEnv(subset, render=False).reset(1)


def test_skill_set_is_stable_and_hides_what_exists():
    env = find_episode("complex_instruction", lambda e: not e.task.condition_holds)
    condition = env.task.instruction.condition.name
    assert condition not in env.world_objects  # a false condition: no such object anywhere...
    assert f"navigate to the {condition}" in env.language_skill_set  # ...yet the skill is listed
    skills = env.language_skill_set
    assert (
        skills.index("put down the object in hand") < skills.index("turn left") < skills.index("turn right")
    )
    assert all(f"navigate to the {name}" in skills for name in env.world_objects)
    env.reset(env.current_episode_index)
    assert env.language_skill_set == skills


# ---- skills and their validity rules (memory rule off: context=None) ----


def test_navigate_pick_up_and_put_down_rules():
    env = find_episode("base", lambda e: e.task.goals[0].verb == "put" and door_of(e, True) is None)
    moved, fixed = env.task.goals[0].target, env.task.goals[0].fixed
    for action, why in [
        (f"pick up the {moved}", "navigate to it first"),
        ("put down the object in hand", "not holding anything"),
    ]:
        _, _, _, info = env.step(action)
        assert info["last_action_success"] == 0.0 and why in info["env_feedback"]
    expert = OracleExpert()
    while env.last_observation["carrying"] != moved:  # the oracle opens the doors on the way, then picks up
        env.step(expert.act(env))
    assert env.last_observation["carrying"] == moved
    _, _, _, info = env.step(f"pick up the {fixed}")
    assert "hands are full" in info["env_feedback"]
    _, _, _, info = env.step(f"navigate to the {moved}")
    assert "holding the" in info["env_feedback"]
    fixed_pos = tuple(env.world_objects[fixed].cur_pos)
    for _ in range(6):  # the oracle opens doors on the way, then navigates to the fixed object
        if tuple(env.world.front_pos) == fixed_pos:
            break
        env.step(expert.act(env))
    assert tuple(env.world.front_pos) == fixed_pos  # navigation ends facing its target
    _, reward, done, info = env.step("put down the object in hand")
    assert info["env_feedback"] == SUCCESS_FEEDBACK and info["task_success"] == 1.0 and reward == 1.0 and done
    assert manhattan(env.world_objects[moved].cur_pos, env.world_objects[fixed].cur_pos) == 1


def all_unlocked_doors_open(env: BabyAIEBEnv) -> bool:
    return all(d.is_open or d.is_locked for d in env.world_objects.values() if d.type == "door")


def test_open_needs_adjacency_and_the_key_of_a_locked_door():
    env = find_episode("base", lambda e: door_of(e, True) is not None and all_unlocked_doors_open(e), "train")
    door = door_of(env, True)
    name, key = f"{door.color} door", f"{door.color} key"
    assert "navigate to it first" in env.step(f"open the {name}")[3]["env_feedback"]
    env.step(f"navigate to the {name}")
    info = env.step(f"open the {name}")[3]
    assert info["last_action_success"] == 0.0 and f"carry the {key}" in info["env_feedback"]
    for action in (
        f"navigate to the {key}",
        f"pick up the {key}",
        f"navigate to the {name}",
        f"open the {name}",
    ):
        info = env.step(action)[3]
        assert info["env_feedback"] == SUCCESS_FEEDBACK, (action, info["env_feedback"])
    assert door.is_open and not door.is_locked
    assert "already open" in env.step(f"open the {name}")[3]["env_feedback"]


def test_go_through_needs_an_open_door_and_changes_room():
    def closed_door_in_start_room(e: BabyAIEBEnv):
        room = e.last_observation["agent_room"]
        doors = [d for d in e.world_objects.values() if d.type == "door" and room in d.rooms]
        return next((d for d in doors if not d.is_open and not d.is_locked), None)

    env = find_episode("base", closed_door_in_start_room)
    door = closed_door_in_start_room(env)
    name = f"{door.color} door"
    env.step(f"navigate to the {name}")
    assert "open it first" in env.step(f"go through the {name}")[3]["env_feedback"]
    before = env.last_observation["agent_room"]
    env.step(f"open the {name}")
    obs, _, _, info = env.step(f"go through the {name}")
    assert info["env_feedback"] == SUCCESS_FEEDBACK
    assert {before, obs["agent_room"]} == set(door.rooms)  # from one of its rooms into the other


def test_turns_rotate_the_agent():
    env = BabyAIEBEnv("base", render=False)
    env.reset(0)
    heading = env.world.agent_dir
    env.step("turn left")
    assert env.world.agent_dir == (heading - 1) % 4
    env.step("turn right")
    env.step("turn right")
    assert env.world.agent_dir == (heading + 1) % 4


# ---- the memory rule ----


def test_memory_rule_gates_navigation_on_what_the_context_shows():
    env = find_episode("base", lambda e: e.task.goals[0].verb in ("pick up", "go to") and door_of(e, True) is None
                       and all_unlocked_doors_open(e), "train")  # fmt: skip
    target = env.task.goals[0].target
    start = env.last_observation
    assert target not in {o["name"] for o in start["objects"]}  # targets start out of view
    info = env.step(f"navigate to the {target}", context=[])[3]
    assert info["env_feedback"] == f"{INVALID}You have not seen the {target}; explore to find it."
    seen = {"objects": [{"name": target}]}  # only the names in a context observation's objects matter
    assert env.step(f"navigate to the {target}", context=[start, seen])[3]["env_feedback"] == SUCCESS_FEEDBACK
    env.reset(env.current_episode_index)
    assert env.step(f"navigate to the {target}", context=None)[3]["env_feedback"] == SUCCESS_FEEDBACK
    env.reset(env.current_episode_index)
    in_view = start["objects"][0]["name"] if start["objects"] else None
    if in_view is not None:  # what the current view shows needs no context
        assert env.step(f"navigate to the {in_view}", context=[])[3]["last_action_success"] == 1.0


def test_memory_rule_gates_going_through_doors():
    def open_unseen_door_of_start_room(e: BabyAIEBEnv):
        room, seen = e.last_observation["agent_room"], {o["name"] for o in e.last_observation["objects"]}
        doors = [d for d in e.world_objects.values() if d.type == "door" and room in d.rooms and d.is_open]
        return next((f"{d.color} door" for d in doors if f"{d.color} door" not in seen), None)

    env = find_episode("base", open_unseen_door_of_start_room)
    door = open_unseen_door_of_start_room(env)
    assert "You have not seen" in env.step(f"go through the {door}", context=[])[3]["env_feedback"]
    assert env.step(f"go through the {door}", context=None)[3]["env_feedback"] == SUCCESS_FEEDBACK


# ---- invalid input and episode ends ----


@pytest.mark.parametrize("action", ["fly to the moon", -1, 999, 2.0, None, True, b"turn left", ["turn left"]])
def test_bad_input_is_an_invalid_action_not_an_exception(action):
    env = BabyAIEBEnv("base", render=False)
    env.reset(0)
    obs, reward, done, info = env.step(action)
    assert info["last_action_success"] == 0.0 and info["env_feedback"].startswith(INVALID)
    assert info["action_id"] == -1 and reward == 0.0 and not done and obs["env_step"] == 1


def test_ids_and_names_are_interchangeable():
    env = BabyAIEBEnv("base", render=False)
    env.reset(0)
    index = env.language_skill_set.index("turn left")
    info = env.step(np.int64(index))[3]
    assert info["action_id"] == index and info["action_description"] == "turn left"
    assert env.step("turn left")[3]["action_id"] == index


def test_episode_ends_after_too_many_invalid_actions_or_steps():
    env = BabyAIEBEnv("base", render=False)
    env.reset(0)
    dones = [env.step("no such skill")[2] for _ in range(MAX_INVALID)]
    assert dones == [False] * (MAX_INVALID - 1) + [True]
    assert "episode is over" in env.step("turn left")[3]["env_feedback"]
    env.reset(0)
    dones = [env.step("turn left")[2] for _ in range(MAX_STEPS)]
    assert dones == [False] * (MAX_STEPS - 1) + [True]


def test_long_horizon_progress_counts_goals():
    env = BabyAIEBEnv("long_horizon", render=False)
    env.reset(0)
    expert, done, progress = OracleExpert(), False, [0.0]
    while not done:
        _, _, done, info = env.step(expert.act(env))
        progress.append(info["task_progress"])
    assert progress == sorted(progress) and progress[-1] == 1.0
    assert len(set(progress)) == len(env.task.goals) + 1  # one increment per goal


# ---- conditional and spatial instructions resolve to the right target ----


def test_conditionals_follow_whether_the_condition_object_exists():
    env = BabyAIEBEnv("complex_instruction", render=False)
    holds = []
    for index in range(env.number_of_episodes):
        env.reset(index)
        task, parsed = env.task, parse_instruction(env.episode_language_instruction)
        exists = parsed.condition.name in env.world_objects
        branch = parsed.goals if exists else parsed.otherwise
        assert task.condition_holds == exists and task.goals[0].target == branch[0].obj.name
        holds.append(exists)
    assert 0.3 <= np.mean(holds) <= 0.7


def test_doing_the_ruled_out_branch_fails_the_episode():
    env = BabyAIEBEnv("complex_instruction", render=False)
    env.reset(0)
    env.task.goals = env.task.other_goals  # steer the oracle into the wrong branch
    expert, done = OracleExpert(), False
    while not done:
        _, reward, done, info = env.step(expert.act(env))
    assert info["task_success"] == 0.0 and reward == 0.0 and info["env_step"] < MAX_STEPS


def test_spatial_references_resolve_to_the_right_target():
    env = BabyAIEBEnv("spatial", render=False)
    kinds = set()
    for index in range(env.number_of_episodes):
        start = env.reset(index)
        ref, target = (
            parse_instruction(env.episode_language_instruction).goals[1].obj,
            env.task.goals[1].target,
        )
        objects = {n: env.world.room_of(o.cur_pos) for n, o in env.world_objects.items() if o.type != "door"}
        if isinstance(ref, StartSide):
            seen = [o for o in start["objects"] if o["type"] == ref.type]
            assert [o["name"] for o in seen if o["direction"] == ref.side] == [target] and len(seen) == 2
        elif isinstance(ref, SameRoomAs):
            assert objects[target] == objects[ref.anchor.name]
            assert [n for n, room in objects.items() if n.endswith(ref.type) and room == objects[target]] == [
                target
            ]
        else:
            assert isinstance(ref, StartRoom) and objects[target] == start["agent_room"]
            assert [
                n for n, room in objects.items() if n.endswith(ref.type) and room == start["agent_room"]
            ] == [target]
        kinds.add(type(ref))
    assert kinds == {StartSide, SameRoomAs, StartRoom}


# ---- the instruction grammar ----


@pytest.mark.parametrize("subset", SUBSETS)
def test_every_generated_instruction_round_trips(subset):
    env = BabyAIEBEnv(subset, render=False)
    for index in range(env.number_of_episodes):
        env.reset(index)
        text = env.episode_language_instruction
        parsed = parse_instruction(text)
        assert render_instruction(parsed) == text and parsed == env.task.instruction


def test_parse_instruction_examples_and_errors():
    parsed = parse_instruction(
        "pick up the red ball, then put it next to the blue box, then open the grey door"
    )
    assert parsed.goals == (
        Goal("pick up", Named("red", "ball")), Goal("put", It(), Named("blue", "box")), Goal("open", Named("grey", "door"))
    )  # fmt: skip
    parsed = parse_instruction("go to the key in the same room as the grey box")
    assert parsed.goals[0].obj == SameRoomAs("key", Named("grey", "box"))
    for junk in (
        "dance",
        "pick up the pink ball",
        "if you see a red ball, pick up the red box",
        "go to it. hello",
    ):
        with pytest.raises(ValueError):
            parse_instruction(junk)


_colors = st.sampled_from(COLOR_NAMES)
_named = st.builds(Named, _colors, st.sampled_from(["ball", "box", "key", "door"]))
_refs = st.one_of(
    _named, st.builds(OpensDoor, _colors), st.builds(FitsKey, _colors), st.builds(ForPurpose, st.sampled_from(["box", "ball"])),
    st.builds(StartSide, st.sampled_from(["ball", "box", "key"]), st.sampled_from(["left", "right"])),
    st.builds(SameRoomAs, st.sampled_from(["ball", "box", "key"]), _named),
    st.builds(StartRoom, st.sampled_from(["ball", "box", "key"])), st.just(It()),
)  # fmt: skip
_goals = st.lists(
    st.one_of(
        st.builds(Goal, st.sampled_from(["go to", "pick up", "open"]), _refs),
        st.builds(Goal, st.just("put"), _refs, _refs),
    ),
    min_size=1,
    max_size=4,
).map(tuple)
_notes = st.none() | st.builds(Note, st.integers(0, len(NOTE_TEMPLATES) - 1), _named)


@given(goals=_goals, condition=st.none() | _named, otherwise=_goals, note=_notes)
def test_render_then_parse_is_the_identity(goals, condition, otherwise, note):
    instruction = Instruction(goals, condition, otherwise if condition else (), note)
    assert parse_instruction(render_instruction(instruction)) == instruction
