"""``env.loop`` (issue 29, item 1): ``loop="eb"`` asks the agent when EmbodiedBench's evaluator asks its planner.

``eb_evaluate_episode`` below is EmbodiedBench's evaluator loop, written from its source at b247936
(``embodiedbench/evaluator/eb_alfred_evaluator.py``, ``EB_AlfredEvaluator.evaluate``; ``eb_habitat_evaluator.py`` runs
the same loop) and ``VLMPlanner.json_to_action`` (``planner/vlm_planner.py``), as ``/work/shared/notes/
embodiedbench.md`` sections 5-6 summarise them. It runs on the double of EBAlfEnv / EBHabEnv
(``tests/fake_embodiedbench.py``); ``MemoryControlEnv(loop="eb")`` runs the same scripted agent through an adapter
over another instance of the double, with the complete gate, and both must execute the same actions, ask the agent as
often, take as many env steps and end with the same success.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from memctrl.backbones.eb_prompts import HISTORY_STEP, eb_history
from memctrl.config import validate_config
from memctrl.envs.eb_results import episode_result
from memctrl.envs.embodiedbench import make_embodiedbench_env
from memctrl.envs.memory_env import MemoryControlEnv
from memctrl.errors import ConfigError
from memctrl.factories import make_memory_env
from memctrl.gates import make_gate
from tests import fake_embodiedbench as fake
from tests.fakes import CountingEnv, EchoBackbone

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
UNPARSEABLE = "I would pick up the apple first."  # json.loads fails: EmbodiedBench's -1, an output error


def plan(names: list[str], *ids: int) -> str:
    """An EmbodiedBench response whose executable plan is ``ids``, each with its name (both decoders agree)."""
    return json.dumps({"visual_state_description": "", "reasoning_and_reflection": "", "language_plan": "",
                       "executable_plan": [{"action_id": i, "action_name": names[i]} for i in ids]})  # fmt: skip


ALFRED, HABITAT = fake.ALFRED_GLOBAL_ACTIONS, fake.HABITAT_ACTIONS
# (env kind, ALFRED's selected_indexes, the agent's responses in order, the action ids the episode executes).
SCRIPTS = {
    # "Put an apple in the fridge.": find, then a failing action mid-plan (replan; "pick up" is never run), an
    # unparseable answer (replan with no env step), a plan used up (replan), a plan whose first action succeeds.
    "alfred_fail_unparseable_success": (
        "eb_alfred", [0],
        [plan(ALFRED, 0, 6, 3), UNPARSEABLE, plan(ALFRED, 3, 1, 6), plan(ALFRED, 4, 7)],
        [0, 6, 3, 1, 6, 4],
    ),
    # "Pick up an apple.": a plan used up, then an empty plan, which ends the episode.
    "alfred_empty_plan": ("eb_alfred", [2], [plan(ALFRED, 1, 0), plan(ALFRED)], [1, 0]),
    # EB's first Habitat episode, "Pick up the apple.": a failure at the plan's second action, fenced non-JSON,
    # then success mid-plan (the last action is never run).
    "habitat_fail_unparseable_success": (
        "eb_habitat", None,
        [plan(HABITAT, 0, 3, 1), "```json\n{'executable_plan': [}\n```", plan(HABITAT, 1, 3, 5)],
        [0, 3, 1, 3],
    ),
}  # fmt: skip


@pytest.fixture
def eb(monkeypatch, tmp_path):
    return fake.install_here(monkeypatch, tmp_path)


class ScriptedAgent:
    """Answers each planner call of an episode with the next response of that episode's script (by instruction);
    embeds an observation as its env step, so each embedding says which observation μ read."""

    embedding_dim = 4
    embeds_context = False
    embeds_action = False

    def __init__(self, scripts: dict[str, list[str]]) -> None:
        self.scripts = {instruction: iter(responses) for instruction, responses in scripts.items()}
        self.batches: list[list[str]] = []  # per act_and_embed call: the instructions it was asked for
        self.contexts: list[list] = []  # per planner call: the memory context it was handed
        self.embed_calls = 0

    @property
    def planner_calls(self) -> int:
        return len(self.contexts)

    def embed(self, observation, instruction, context=(), action=None, *, action_names=None):
        self.embed_calls += 1
        return torch.full((self.embedding_dim,), float(observation["env_step"]))

    def act_and_embed(self, observations, instructions, contexts, action_names):
        self.batches.append(list(instructions))
        self.contexts += [list(context) for context in contexts]
        responses = [next(self.scripts[instruction]) for instruction in instructions]
        return responses, torch.stack([torch.full((self.embedding_dim,), float(o["env_step"])) for o in observations])

    def should_keep_batch(self, observations, instructions, contexts):
        return [True] * len(observations)

    def reseed(self, seed):
        pass


# -- EmbodiedBench's evaluator, as a reference -----------------------------------------------------------------


def json_to_action(output: str, num_actions: int) -> list[int] | int:
    """``VLMPlanner.json_to_action`` (``planner/vlm_planner.py``, ``action_key='action_id'``; notes section 5)."""
    try:
        ids = [entry["action_id"] for entry in json.loads(output)["executable_plan"]]
    except Exception:  # JSONDecodeError or any other exception: output_json_error += 1, return -1
        return -1
    if not ids:
        return -2  # an empty list: the evaluator ends the episode
    if not 0 <= ids[0] < num_actions:
        return -1  # an out-of-range id at position 0
    for i, action_id in enumerate(ids):
        if not 0 <= action_id < num_actions:
            return ids[:i]  # a later one truncates the plan
    return ids


def eb_evaluate_episode(env, responses: list[str]) -> dict:
    """One episode of ``EB_AlfredEvaluator.evaluate()`` (``evaluator/eb_alfred_evaluator.py`` at b247936; notes
    section 6) on the double ``env``, with ``planner.act`` answering ``responses`` in order."""
    script = iter(responses)
    env.reset()  # obs = self.env.reset(); planner.reset() empties episode_act_feedback
    history: list[tuple[int, str]] = []  # VLMPlanner.episode_act_feedback: [action_id, env_feedback] per env step
    histories = []  # the history each planner call's prompt showed (process_prompt's "The action history:")
    done = False
    task_success = 0.0
    while not done:  # `while not done:`
        histories.append(list(history))
        output = next(script)  # action, reasoning = self.planner.act(img_path, user_instruction)
        action = json_to_action(output, len(env.language_skill_set))  # act() counts planner_steps += 1
        if action == -2:  # empty plan: episode_info['empty_plan'] = 1, then break
            break
        if action == -1:  # env._cur_invalid_actions += 1, reward -1; break at the limit, else replan, no env step
            env._cur_invalid_actions += 1
            if env._cur_invalid_actions >= env._max_invalid_actions:
                break
            continue
        for action_id in action[: min(env._max_episode_steps - env._current_step, len(action))]:  # open loop
            _, _, done, info = env.step(action_id, reasoning=output)
            history.append((info["action_id"], info["env_feedback"]))  # self.planner.update_info(info)
            task_success = float(info["task_success"])
            # "Invalid action or task complete. If invalid then Replanning."
            if done or not info["last_action_success"]:
                break
    return {"executed": list(env.step_calls), "planner_steps": len(histories), "env_steps": env._current_step,
            "task_success": task_success, "histories": histories}  # fmt: skip


def _raw_env(kind: str, selected_indexes):
    if kind == "eb_alfred":
        return fake.EBAlfEnv("base", selected_indexes=selected_indexes)
    return fake.EBHabEnv("base")


def _adapter(kind: str, selected_indexes):
    options = {"selected_indexes": selected_indexes} if kind == "eb_alfred" else {}
    return make_embodiedbench_env(kind, eval_set="base", resolution=8, **options)


def _play(adapter, agent, loop: str):
    env = MemoryControlEnv([adapter], agent, horizon=None, memory_rule=False, episodes="sequential", loop=loop)
    rollout = env.rollout(40, make_gate("complete"), break_when_any_done=True)
    assert rollout["next", "done"][0, -1]  # the episode ended inside the rollout
    return env, rollout[0]


# -- loop: eb against the reference ---------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(SCRIPTS))
def test_the_eb_loop_plays_as_embodiedbenchs_evaluator(eb, name):
    kind, selected, responses, executed = SCRIPTS[name]
    raw = _raw_env(kind, selected)
    reference = eb_evaluate_episode(raw, responses)
    assert reference["executed"] == executed  # the reference itself: plans run open loop, cut at a failure

    adapter = _adapter(kind, selected)
    agent = ScriptedAgent({raw.episode_language_instruction: responses})
    env, rollout = _play(adapter, agent, "eb")
    assert adapter._env.step_calls == reference["executed"]
    assert agent.planner_calls == reference["planner_steps"] == len(responses)
    assert adapter._env._current_step == reference["env_steps"]
    assert float(rollout["next", "task_success"][-1]) == reference["task_success"]
    # The result file counts planner calls as EmbodiedBench's does, not MDP steps.
    assert episode_result(env.finished_infos[0])["planner_steps"] == reference["planner_steps"]
    # One MDP step per action handed to the env (an executed one, or the -1 / -2 of a plan with none); the
    # complete gate kept each, and μ read each observation's embedding: from the planner call, or else from
    # the embed-only call (every step that followed a plan).
    bank = env.banks[0]
    names = list(adapter.language_skill_set)
    no_action = sum(json_to_action(r, len(names)) in (-1, -2) for r in responses)
    assert rollout.shape[0] == len(bank) == reference["env_steps"] + no_action
    assert rollout["embedding"][:, 0].tolist() == [float(entry.step) for entry in bank]
    assert agent.embed_calls == rollout.shape[0] - agent.planner_calls
    # Complete memory with no horizon renders EmbodiedBench's history of executed steps at every planner call
    # (MemCtrl's history also shows the kept -1 steps, as "no valid action": docs/embodiedbench.md).
    for context, history in zip(agent.contexts, reference["histories"], strict=True):
        executed_steps = [entry for entry in context if entry.action]
        eb_text = "".join(HISTORY_STEP.format(step=i, action_id=a, name=names[a], feedback=feedback)
                          for i, (a, feedback) in enumerate(history))  # fmt: skip
        assert eb_history(executed_steps, names) == eb_text


def test_the_eb_loop_asks_only_the_sub_episodes_whose_plan_ran_out(eb):
    apple_in_fridge, pick_up = fake.ALFRED_TASKS[0][0], fake.ALFRED_TASKS[2][0]
    adapters = [_adapter("eb_alfred", [0]), _adapter("eb_alfred", [2])]
    agent = ScriptedAgent({apple_in_fridge: [plan(ALFRED, 0, 3, 1)], pick_up: [plan(ALFRED, 0), plan(ALFRED, 3)]})
    env = MemoryControlEnv(adapters, agent, horizon=None, memory_rule=False, episodes="sequential", loop="eb")
    td = env.reset()
    for _ in range(2):
        td["action"] = torch.ones(2, 1)
        td = env.step(td)["next"]
    # Both start; after one step only the one-action plan is used up; after two the other is still mid-plan.
    assert agent.batches == [[apple_in_fridge, pick_up], [pick_up]]
    assert td["done"].squeeze(-1).tolist() == [False, True] and agent.embed_calls == 2
    assert [a._env.step_calls for a in adapters] == [[0, 3], [0, 3]]


# -- loop: memctrl, and the option's wiring --------------------------------------------------------------------


def test_the_memctrl_loop_asks_at_every_step_and_runs_each_plans_first_action(eb):
    responses = [plan(ALFRED, 0, 3), plan(ALFRED, 3, 1), plan(ALFRED, 1, 6), plan(ALFRED, 6, 4), plan(ALFRED, 4)]
    adapter = _adapter("eb_alfred", [0])
    agent = ScriptedAgent({fake.ALFRED_TASKS[0][0]: responses})
    env = MemoryControlEnv([adapter], agent, horizon=None, memory_rule=False, episodes="sequential")
    assert env.loop == "memctrl"  # the default
    rollout = env.rollout(40, make_gate("complete"), break_when_any_done=True)[0]
    assert adapter._env.step_calls == [0, 3, 1, 6, 4] and float(rollout["next", "task_success"][-1]) == 1.0
    assert agent.planner_calls == rollout.shape[0] == 5 and agent.embed_calls == 0
    assert agent.batches == [[fake.ALFRED_TASKS[0][0]]] * 5
    assert episode_result(env.finished_infos[0])["planner_steps"] == 5


def _compose(overrides: list[str]):
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        return compose(config_name="default", overrides=overrides)


def test_env_loop_is_read_from_the_config_and_a_bad_value_names_the_valid_ones():
    for env_group in sorted(p.stem for p in (CONFIGS / "env").glob("*.yaml")):
        assert _compose([f"env={env_group}"]).env.loop == "memctrl"
    cfg = _compose(["env.loop=eb"])
    validate_config(cfg)
    assert make_memory_env(cfg, backbone=EchoBackbone(), eval_set="base", split="eval", num_envs=1).loop == "eb"
    with pytest.raises(ConfigError, match=r"env\.loop='open' is not valid; choose one of \['memctrl', 'eb'\]"):
        validate_config(_compose(["env.loop=open"]))
    with pytest.raises(ValueError, match=r"loop='open' is not one of \['memctrl', 'eb'\]"):
        MemoryControlEnv([CountingEnv()], EchoBackbone(), loop="open")
