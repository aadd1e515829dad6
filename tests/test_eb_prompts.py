"""EmbodiedBench's own prompt for EB-ALFRED / EB-Habitat (``memctrl.backbones.eb_prompts``), and the expert using it."""

from __future__ import annotations

import numpy as np
import pytest

from memctrl.backbones.eb_prompts import (
    EB_JSON_TEMPLATE,
    eb_action_messages,
    eb_embed_messages,
    eb_episode_text,
    eb_examples,
    eb_prompt_data,
)
from memctrl.backbones.prompts import IMPORTANT_RULES
from memctrl.memory import MemoryEntry

ALFRED_ACTIONS = ["find a Apple", "pick up the Apple", "find a Fridge", "open the Fridge", "find a Cabinet_2"]
HABITAT_ACTIONS = ["navigate to the sofa", "pick up the apple", "place at the sofa"]
OBS = {"head_rgb": np.zeros((4, 4, 3), np.uint8), "description": "", "env_step": 2, "eval_set": "base"}


def text_of(messages) -> str:
    return "".join(part["text"] for part in messages[0]["content"] if part["type"] == "text")


def entry(step: int, action: str, feedback: str) -> MemoryEntry:
    return MemoryEntry(observation={"head_rgb": np.full((4, 4, 3), step, np.uint8)}, action=action,
                       feedback=feedback, step=step)  # fmt: skip


def test_embodiedbenchs_texts_are_stored_verbatim():
    alfred, habitat = eb_prompt_data("eb_alfred"), eb_prompt_data("eb_habitat")
    assert [len(alfred["examples"]), len(alfred["long_horizon_examples"]), len(habitat["examples"])] == [
        10,
        7,
        10,
    ]
    assert alfred["examples"][0].startswith(
        "Human instruction: Pick up the alarm clock and turn on the lamp.\nOutput:"
    )
    assert '{"action_id": 57, "action_name": "find a AlarmClock"}' in alfred["examples"][0]  # the v0 ids
    assert "5. **Multiple Instances**: There may be multiple instances of the same object, distinguished by an " \
           "index following their names, e.g., Cabinet_2, Cabinet_3." in alfred["system_prompt"]  # fmt: skip
    assert (
        "• Navigation: Parameterized by the name of the receptacle to navigate to."
        in habitat["system_prompt"]
    )
    assert eb_examples("eb_alfred", "long_horizon") == alfred["long_horizon_examples"]
    assert eb_examples("eb_habitat", "long_horizon") == habitat["examples"]  # Habitat has one example set
    with pytest.raises(ValueError, match=r"'babyai_eb' has no EmbodiedBench prompt; valid: \('eb_alfred'"):
        eb_prompt_data("babyai_eb")


def test_first_step_prompt_is_embodiedbenchs_with_the_important_rules():
    messages, images = eb_action_messages(
        OBS, "Put an apple in the fridge.", [], ALFRED_ACTIONS, env="eb_alfred"
    )
    text = text_of(messages)
    system = eb_prompt_data("eb_alfred")["system_prompt"]
    assert system.split("{}")[0] in text  # role and validity rules, verbatim
    assert "## The available action id (0 ~ 4) and action names are: \naction id 0: find a Apple, \naction id 1: " \
           "pick up the Apple," in text  # fmt: skip
    assert [f"## Task Execution Example {i}: \n " in text for i in range(11)] == [True] * 10 + [False]
    assert system.split("{}")[-1] + "\n" + IMPORTANT_RULES in text  # the guidelines, then the paper's rules
    assert (
        "locked door" not in text and "key of its colour" not in text
    )  # BabyAI-EB's rule stays in BabyAI-EB's
    # EB's instruction sentence ends the episode text; the observation follows, then EB's first-step request.
    content = messages[0]["content"]
    assert [part["type"] for part in content] == ["text", "image", "text"]
    # OBS has no description: the header is only the view's label.
    assert content[0]["text"].endswith("## Now the human instruction is: Put an apple in the fridge.\n\n## Current view:")
    assert content[2]["text"].startswith("\nYou are supposed to output in json.")
    assert "output the action id (0 ~ 4) from the available actions to excute." in text
    assert text.endswith(EB_JSON_TEMPLATE)
    assert images[0] is OBS["head_rgb"] and len(images) == 1


def test_the_memory_is_embodiedbenchs_action_history():
    memory = [entry(0, "find a Apple", "Last action executed successfully."),
              entry(3, "", "Last action is invalid. The plan held no action from the available actions.")]  # fmt: skip
    messages, _ = eb_action_messages(OBS, "Put an apple in the fridge", memory, ALFRED_ACTIONS, env="eb_alfred",
                                     json_template=False)  # fmt: skip
    text = text_of(messages)
    assert "## Task Execution Example  9: \n " in text  # EmbodiedBench's heading once there is a history
    assert "\n\n The action history:\nStep 0, action id 0, find a Apple, env feedback: Last action executed " \
           "successfully.\nStep 3, no valid action, env feedback: Last action is invalid." in text  # fmt: skip
    assert text.endswith(
        "Considering the above interaction history and the current image state, to achieve the human instruction: "
        "'Put an apple in the fridge', you are supposed to output in json. You need to describe current visual "
        "state from the image, summarize interaction history and environment feedback and reason why the last "
        "action or plan failed and did not finish the task, output your new plan to achieve the goal from current "
        "state. At the end, output the excutable plan with action ids(0 ~ 4) from the available actions."
    )


def test_the_episode_text_header_and_image_come_first_so_the_embedding_span_is_the_same():
    memory = [entry(1, "navigate to the sofa", "Last action executed successfully.")]
    messages, images = eb_action_messages(OBS, "Move the apple", memory, HABITAT_ACTIONS, env="eb_habitat",
                                          context_images=1)  # fmt: skip
    prefix, prefix_images = eb_embed_messages(OBS, "Move the apple", memory, HABITAT_ACTIONS, env="eb_habitat")
    assert messages[0]["content"][:2] == prefix[0]["content"]
    assert prefix[0]["content"][0]["text"].startswith(
        eb_episode_text("eb_habitat", "Move the apple", HABITAT_ACTIONS, first_step=False) + "\n\n## Current view:"
    )
    assert images[0] is prefix_images[0] and np.array_equal(images[1], memory[0].observation["head_rgb"])
    assert [part["type"] for part in messages[0]["content"]] == ["text", "image", "text", "image", "text"]
    assert "The action history:\nStep 1, action id 0" in messages[0]["content"][2]["text"]


def test_subset_and_shots_pick_embodiedbenchs_examples():
    long_obs = {**OBS, "eval_set": "long_horizon"}
    text = text_of(eb_action_messages(long_obs, "Do it", [], ALFRED_ACTIONS, env="eb_alfred")[0])
    assert "## Task Execution Example 6:" in text and "## Task Execution Example 7:" not in text
    assert eb_examples("eb_alfred", "long_horizon")[0] in text
    none = text_of(eb_action_messages(OBS, "Do it", [], HABITAT_ACTIONS, env="eb_habitat", n_shots=0)[0])
    assert "Task Execution Example" not in none


def test_the_openai_expert_prompts_an_eb_env_with_embodiedbenchs_prompt(monkeypatch, tmp_path):
    pytest.importorskip("openai")
    from memctrl.envs import embodiedbench
    from memctrl.experts import OpenAIExpert
    from tests import fake_embodiedbench
    from tests.test_api_expert import ChatServer, plan

    installed = fake_embodiedbench.install(monkeypatch, tmp_path / "eb")
    monkeypatch.setattr(embodiedbench, "X_TMP_DIR", str(installed.x_tmp_dir))
    monkeypatch.setenv("MEMCTRL_TEST_KEY", "sk-test")
    server = ChatServer()
    try:
        env = embodiedbench.EBAlfredAdapter("long_horizon", resolution=8)
        env.reset(episode_index=2)
        for response_format, template in [({"type": "json_object"}, False), (None, True)]:
            server.answer(plan("find a Apple"))
            expert = OpenAIExpert(eb_prompt="eb_alfred", base_url=server.base_url, model="gpt-4o", api_key_env=
                                  "MEMCTRL_TEST_KEY", cache_dir=tmp_path / str(template),
                                  response_format=response_format)  # fmt: skip
            expert.reset(env)
            assert expert.act(env) == "find a Apple"
            text = "".join(p.get("text", "") for p in server.requests[-1][1]["messages"][0]["content"])
            assert (
                eb_examples("eb_alfred", "long_horizon")[6] in text
                and "Task Execution Example 7:" not in text
            )
            assert text.endswith(EB_JSON_TEMPLATE) is template  # EmbodiedBench adds it only without a schema
        with pytest.raises(ValueError, match="eb_prompt='babyai_eb' is not one of"):
            OpenAIExpert(eb_prompt="babyai_eb", base_url=server.base_url, model="m", cache_dir=tmp_path)
    finally:
        server.httpd.shutdown()
        server.httpd.server_close()
