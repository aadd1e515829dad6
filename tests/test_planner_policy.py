"""ContextPlanner: EmbodiedBench's response shape, no state between calls, documented imperfections, targets
resolved from exactly what the context holds, the simple keep rule, and better success with memory than without."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from memctrl.envs.babyai import SUBSETS, BabyAIEBEnv
from memctrl.envs.babyai.planner_policy import ContextPlanner, PlannerConfig
from memctrl.memory import MemoryBank, MemoryEntry, update_memory

PERFECT = PlannerConfig(p_random_action=0.0, p_hallucinate=0.0)
SKILLS = [
    "navigate to the red ball", "navigate to the green ball", "navigate to the blue box", "navigate to the grey key",
    "navigate to the grey door", "navigate to the yellow door", "pick up the red ball", "pick up the green ball",
    "pick up the blue box", "pick up the grey key", "put down the object in hand", "open the grey door",
    "open the yellow door", "turn left", "turn right", "go through the grey door", "go through the yellow door",
]  # fmt: skip


def sighting(
    name: str, direction: str = "ahead", distance: int = 3, room=(0, 0), state: str | None = None
) -> dict:
    color, type_ = name.split()
    return {"name": name, "type": type_, "color": color, "state": state, "direction": direction,
            "distance": distance, "room": room}  # fmt: skip


def observation(*objects: dict, step: int = 3, room=(0, 0), carrying: str | None = None) -> dict:
    return {
        "description": "",
        "objects": list(objects),
        "carrying": carrying,
        "agent_room": room,
        "env_step": step,
    }


def entry(obs: dict, action: str = "turn left", success: bool = True) -> MemoryEntry:
    feedback = "Last action executed successfully." if success else "Last action is invalid."
    return MemoryEntry(obs, action, feedback, obs["env_step"], success=success)


def action_of(planner: ContextPlanner, obs: dict, instruction: str, context=()) -> str:
    return planner.act(obs, instruction, list(context), SKILLS)["executable_plan"][0]["action_name"]


def test_response_has_embodiedbench_shape():
    response = ContextPlanner().act(observation(), "pick up the red ball", [], SKILLS)
    assert set(response) == {
        "visual_state_description",
        "reasoning_and_reflection",
        "language_plan",
        "executable_plan",
    }
    (step,) = response["executable_plan"]
    assert SKILLS[step["action_id"]] == step["action_name"]


def test_config_rejects_non_probabilities():
    with pytest.raises(ValueError, match="p_hallucinate"):
        PlannerConfig(p_hallucinate=1.5)


def test_planner_is_stateless_beyond_its_random_generator():
    instruction = "if you see a green ball, pick up the red ball; otherwise pick up the blue box"
    obs, context = (
        observation(sighting("grey door", state="closed")),
        [entry(observation(sighting("blue box")))],
    )
    fresh, used = ContextPlanner(PlannerConfig(seed=5)), ContextPlanner(PlannerConfig(seed=5))
    for _ in range(7):  # a different call history...
        used.act(observation(sighting("red ball")), "go to the red ball", [], SKILLS)
    used.rng = copy.deepcopy(fresh.rng)  # ...and the same generator state give the same answers
    assert [fresh.act(obs, instruction, context, SKILLS) for _ in range(20)] == [
        used.act(obs, instruction, context, SKILLS) for _ in range(20)
    ]


def test_p_random_action_draws_uniformly_from_the_skill_list():
    planner = ContextPlanner(PlannerConfig(p_random_action=1.0, p_hallucinate=0.0))
    names = [action_of(planner, observation(), "pick up the red ball") for _ in range(400)]
    counts = np.array([names.count(n) for n in SKILLS])
    assert counts.min() > 0 and counts.max() < 3 * counts.mean()


def test_p_hallucinate_navigates_to_unseen_instruction_objects_which_the_memory_rule_refuses():
    env = BabyAIEBEnv("base", render=False)
    obs = env.reset(0)
    planner = ContextPlanner(PlannerConfig(p_random_action=0.0, p_hallucinate=1.0))
    response = planner.act(obs, env.episode_language_instruction, [], env.language_skill_set)
    name = response["executable_plan"][0]["action_name"]
    target = env.task.goals[0].target
    assert name == f"navigate to the {target}"  # the target starts out of view
    assert "You have not seen" in env.step(name, context=[])[3]["env_feedback"]


def test_acts_on_what_the_context_shows_and_explores_otherwise():
    planner, task = ContextPlanner(PERFECT), "pick up the red ball"
    unseen = action_of(planner, observation(), task)
    assert unseen.startswith("turn")  # nothing known: look around
    seen_before = [entry(observation(sighting("red ball", room=(1, 0)), step=1))]
    assert action_of(planner, observation(), task, seen_before) == "navigate to the red ball"
    facing = observation(sighting("red ball", distance=1))
    assert action_of(planner, facing, task) == "pick up the red ball"
    facing_full = observation(sighting("red ball", distance=1), carrying="grey key")
    assert action_of(planner, facing_full, task) == "put down the object in hand"


def test_explores_doors_it_has_no_record_of_going_through():
    planner, task = ContextPlanner(PERFECT), "pick up the red ball"
    doors = observation(
        sighting("grey door", state="open"), sighting("yellow door", state="open", distance=5)
    )
    assert action_of(planner, doors, task) == "go through the grey door"  # nearest first
    went = [entry(observation(sighting("grey door", distance=1, state="open")), "go through the grey door")]
    assert action_of(planner, doors, task, went) == "go through the yellow door"
    closed = observation(sighting("grey door", state="closed"))
    assert action_of(planner, closed, task) == "navigate to the grey door"
    at_closed = observation(sighting("grey door", state="closed", distance=1))
    assert action_of(planner, at_closed, task) == "open the grey door"


def test_fetches_the_remembered_key_of_a_locked_door():
    planner, task = ContextPlanner(PERFECT), "open the grey door"
    locked = observation(sighting("grey door", state="locked", distance=1))
    assert action_of(planner, locked, task).startswith("turn")  # no key known
    key_seen = [entry(observation(sighting("grey key"), step=1))]
    assert action_of(planner, locked, task, key_seen) == "navigate to the grey key"
    assert (
        action_of(planner, observation(sighting("grey key", distance=1)), task, [entry(locked)])
        == "pick up the grey key"
    )
    assert (
        action_of(planner, observation(carrying="grey key"), task, [entry(locked)])
        == "navigate to the grey door"
    )
    with_key = observation(sighting("grey door", state="locked", distance=1), carrying="grey key")
    assert action_of(planner, with_key, task) == "open the grey door"


def test_start_view_references_need_the_step_zero_observation():
    planner, task = (
        ContextPlanner(PERFECT),
        "go to the blue box, then pick up the ball that was on your left when you started",
    )
    start = observation(sighting("red ball", "left"), sighting("green ball", "right"), step=0)
    went = entry(observation(sighting("blue box", distance=1), step=4), "navigate to the blue box")
    now = observation(step=5)
    assert action_of(planner, now, task, [entry(start), went]) == "navigate to the red ball"
    assert action_of(planner, now, task, [went]).startswith("turn")  # forgot the start: cannot resolve it
    right = task.replace("left", "right")
    assert action_of(planner, now, right, [entry(start), went]) == "navigate to the green ball"


def test_same_room_references_need_both_sightings():
    planner, task = ContextPlanner(PERFECT), "pick up the ball in the same room as the blue box"
    balls = [
        entry(observation(sighting("red ball", room=(0, 0)), sighting("green ball", room=(1, 1)), step=1))
    ]
    box = observation(sighting("blue box", room=(1, 1)))
    assert action_of(planner, box, task, balls) == "navigate to the green ball"
    assert action_of(planner, box, task).startswith("turn")


def test_conditionals_wait_for_evidence_before_taking_the_otherwise_branch():
    planner = ContextPlanner(PERFECT)
    task = "if you see a green ball, pick up the red ball; otherwise pick up the blue box"
    known = [entry(observation(sighting("red ball"), sighting("blue box"), step=1))]
    assert action_of(planner, observation(step=2), task, known).startswith("turn")  # not settled yet
    saw_it = [entry(observation(sighting("green ball"), step=1)), *known]
    assert action_of(planner, observation(step=2), task, saw_it) == "navigate to the red ball"
    assert action_of(planner, observation(step=15), task, known) == "navigate to the blue box"
    rooms = [entry(observation(step=k, room=room)) for k, room in enumerate([(0, 0), (1, 0), (1, 1), (0, 1)])]
    assert action_of(planner, observation(step=5), task, known + rooms) == "navigate to the blue box"


def test_goals_done_are_read_off_the_context():
    planner, task = (
        ContextPlanner(PERFECT),
        "pick up the red ball, then put it next to the blue box, then open the grey door",
    )
    box = entry(observation(sighting("blue box", room=(1, 1)), step=1))
    holding = observation(step=4, carrying="red ball")
    assert action_of(planner, holding, task, [box]) == "navigate to the blue box"
    facing_box = observation(sighting("blue box", distance=1), step=5, carrying="red ball")
    assert action_of(planner, facing_box, task, [box]) == "put down the object in hand"
    put = entry(facing_box, "put down the object in hand")
    door = entry(observation(sighting("grey door", state="closed"), step=2))
    assert action_of(planner, observation(step=6), task, [door, put]) == "navigate to the grey door"
    # Without the put-down in context, the red ball is not in hand and the first goal looks undone.
    assert (
        action_of(planner, observation(sighting("red ball", distance=1), step=6), task, [door])
        == "pick up the red ball"
    )


def test_leaves_doors_that_a_later_goal_opens_closed():
    planner, task = ContextPlanner(PERFECT), "pick up the red ball, then open the grey door"
    doors = observation(
        sighting("grey door", state="closed"), sighting("yellow door", state="closed", distance=6)
    )
    assert action_of(planner, doors, task) == "navigate to the yellow door"


def test_should_keep_is_the_documented_simple_rule():
    planner, task = ContextPlanner(), "pick up the red ball"
    door = observation(sighting("grey door", state="closed"))
    assert planner.should_keep(door, task, [])
    assert not planner.should_keep(door, task, [entry(door)])  # already in context
    assert planner.should_keep(observation(sighting("red ball")), task, [entry(door)])
    assert not planner.should_keep(observation(sighting("blue box")), task, [])  # not mentioned
    spatial = "go to the blue box, then pick up the ball that was on your left when you started"
    assert planner.should_keep(observation(step=0), spatial, [])
    assert planner.should_keep(
        observation(sighting("green ball")), spatial, []
    )  # a ball: the referent's type


def success_rate(subset: str, horizon: int | None, keep: bool) -> float:
    """The planner with default imperfections over a subset's eval episodes, memory rule on."""
    env, planner = BabyAIEBEnv(subset, render=False), ContextPlanner(PlannerConfig(seed=0))
    successes = []
    for index in range(env.number_of_episodes):
        obs, done, bank = env.reset(index), False, MemoryBank(horizon=horizon)
        while not done:
            context = bank.context()
            response = planner.act(obs, env.episode_language_instruction, context, env.language_skill_set)
            action = response["executable_plan"][0]["action_name"]
            next_obs, _, done, info = env.step(action, context=[e.observation for e in context])
            entry_ = MemoryEntry(
                obs, action, info["env_feedback"], obs["env_step"], success=bool(info["last_action_success"])
            )
            update_memory(bank, entry_, keep)
            obs = next_obs
        successes.append(info["task_success"])
    return float(np.mean(successes))


def test_memory_helps_no_memory_lt_horizon_three_lt_unlimited():
    none = np.mean([success_rate(s, None, keep=False) for s in SUBSETS])
    tight = np.mean([success_rate(s, 3, keep=True) for s in SUBSETS])
    full = np.mean([success_rate(s, None, keep=True) for s in SUBSETS])
    assert none <= 0.35 and full >= 0.6
    assert none + 0.1 < tight < full - 0.1


def test_irrelevant_context_distracts_the_planner():
    """p_distract: each context entry showing nothing the instruction names raises the random-skill chance."""
    env = BabyAIEBEnv("base", render=False)
    obs = env.reset(0)
    instruction = env.episode_language_instruction
    blank = MemoryEntry(observation={**obs, "objects": []}, action="turn left", feedback="ok", step=0)
    planner = ContextPlanner(PlannerConfig(p_random_action=0.0, p_hallucinate=0.0, p_distract=0.1, seed=0))
    focused = [planner.act(obs, instruction, [], env.language_skill_set) for _ in range(200)]
    distracted = [planner.act(obs, instruction, [blank] * 5, env.language_skill_set) for _ in range(400)]
    assert len({json.dumps(r["executable_plan"]) for r in focused}) == 1  # no context: always the plan
    plans = [r["reasoning_and_reflection"] for r in distracted]
    assert 0.4 < sum(p == "I try something different." for p in plans) / len(plans) < 0.6  # 5 x 0.1 = 0.5


def test_with_nothing_new_to_explore_it_leaves_through_a_door_in_view_without_memory():
    # The grey door was passed (in context); nothing else is known. Without tracking how long it has looked
    # around, it sometimes turns and sometimes goes back through the door it sees.
    planner, task = ContextPlanner(PERFECT), "pick up the red ball"
    went = [entry(observation(sighting("grey door", distance=1, state="open")), "go through the grey door")]
    here = observation(sighting("grey door", state="open", distance=2))
    actions = {action_of(planner, here, task, went) for _ in range(40)}
    assert actions == {"go through the grey door", "turn left", "turn right"}
    # A passed door out of view is not an exit: it turns to look for one.
    away = observation()
    assert {action_of(planner, away, task, went) for _ in range(20)} <= {"turn left", "turn right"}
