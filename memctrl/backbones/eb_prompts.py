"""EmbodiedBench's own acting prompt for EB-ALFRED and EB-Habitat, with the paper's changes on top.

The text is EmbodiedBench's (commit ``b247936``), verbatim: the system prompt of each simulator (``alfred_system_prompt``
/ ``habitat_system_prompt`` in ``evaluator/config/system_prompts.py``: who the robot is, each skill and its
validity rule, the numbered action list, the guidelines, ALFRED's "Multiple Instances" included), its in-context
examples (``evaluator/config/{alfred,alfred_long_horizon,habitat}_examples.json``; ``n_shots: 10`` in
``configs/eb-{alf,hab}.yaml``; ALFRED's ``long_horizon`` subset uses its own 7), and ``VLMPlanner.process_prompt``'s
sentences around the instruction and the action history (``planner/vlm_planner.py``, typos such as "excute" kept).
The texts live in ``memctrl/backbones/eb_prompts/<env>.json``; the short planner sentences are below.

What the paper changes (section "MLLM Prompts & Decoder Modifications"), and what MemCtrl's pipeline needs:

* the "Important Rules" block (``memctrl.backbones.prompts.IMPORTANT_RULES``) follows EmbodiedBench's guidelines
  (``important_rules=False`` leaves EmbodiedBench's system prompt alone);
* the action history is the memory: only the steps the gate kept, each ``Step {env step}, action id {id}, {name},
  env feedback: {feedback}`` (EmbodiedBench numbers every executed step 0, 1, 2, ...; a kept step keeps its env
  step, so the gaps show what was dropped; a kept step whose plan held no valid action reads ``no valid action``);
* decoding is by action name (``memctrl.backbones.decoding``), which needs nothing from the prompt;
* the user turn opens with EmbodiedBench's system prompt and the instruction (:func:`eb_episode_text`, the same at
  every step of an episode, so ``HFBackbone`` reuses its KV cache), then ``prompts.observation_header`` and the
  current image, then the history and EmbodiedBench's closing sentences. The memory head's embedding is pooled up
  to the end of the current image, so :func:`eb_embed_messages` is this prompt's prefix. EmbodiedBench puts the
  image first and its whole text after it; ``image_first=True`` does too, and the embedding is then pooled up to
  the end of the episode text and the observation's description (:func:`eb_span_text`, whose last token
  ``HFBackbone`` finds), so it still reads ``(O_c, I)`` and nothing of the memory;
* ``context_images`` shows the images of the last kept observations (EmbodiedBench's ``multistep`` shows the last
  k steps' images, kept or not).

EmbodiedBench appends its JSON description (``planner_utils.template``) only for models served without a JSON
schema (Claude, InternVL, Qwen2-VL-72B; its issue #7 adds Qwen2.5-VL); ``json_template`` says whether to.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

from memctrl.backbones.prompts import HEADER_START, IMPORTANT_RULES, ChatPrompt, observation_header
from memctrl.memory import MemoryEntry

EB_PROMPT_ENVS = ("eb_alfred", "eb_habitat")
EB_N_SHOTS = 10  # configs/eb-alf.yaml and eb-hab.yaml: n_shots
DATA_DIR = Path(__file__).with_name("eb_prompts")

# planner/planner_utils.py: `template` (the JSON description for models without schema decoding), verbatim.
EB_JSON_TEMPLATE = (
    "\nThe output json format should be {'visual_state_description':str, 'reasoning_and_reflection':str, "
    "'language_plan':str, 'executable_plan':List[{'action_id':int, 'action_name':str}...]}\n"
    "The fields in above JSON follows the purpose below:\n"
    "1. visual_state_description is for description of current state from the visual image, \n"
    "2. reasoning_and_reflection is for summarizing the history of interactions and any available environmental "
    "feedback. Additionally, provide reasoning as to why the last action or plan failed and did not finish the "
    "task, \n"
    "3. language_plan is for describing a list of actions to achieve the user instruction. Each action is started "
    "by the step number and the action name, \n"
    "4. executable_plan is a list of actions needed to achieve the user instruction, with each action having an "
    "action ID and a name.\n"
    "5. keep your plan efficient and concise.\n"
    "!!! Please do not output any other thing more than the above-mentioned JSON, do not include ```json and "
    "```!!!.\n"
)
# planner/vlm_planner.py: VLMPlanner.process_prompt (chat_history=False, use_feedback=True, with an image).
FIRST_STEP = (
    " You are supposed to output in json. You need to describe current visual state from the image, output your "
    "reasoning steps and plan. At the end, output the action id (0 ~ {last}) from the available actions to excute."
)
HISTORY_HEADER = "\n\n The action history:"
HISTORY_STEP = "\nStep {step}, action id {action_id}, {name}, env feedback: {feedback}"
HISTORY_INVALID_STEP = (
    "\nStep {step}, no valid action, env feedback: {feedback}"  # MemCtrl's: EB never shows one
)
LATER_STEP = (
    "\n\n Considering the above interaction history and the current image state, to achieve the human "
    "instruction: '{instruction}', you are supposed to output in json. You need to describe current visual state "
    "from the image, summarize interaction history and environment feedback and reason why the last action or plan "
    "failed and did not finish the task, output your new plan to achieve the goal from current state. At the end, "
    "output the excutable plan with action ids(0 ~ {last}) from the available actions."
)


@functools.cache
def eb_prompt_data(env: Literal["eb_alfred", "eb_habitat"]) -> dict[str, Any]:
    """EmbodiedBench's system prompt and examples for ``env`` (``eb_prompts/<env>.json``)."""
    if env not in EB_PROMPT_ENVS:
        raise ValueError(f"env={env!r} has no EmbodiedBench prompt; valid: {EB_PROMPT_ENVS}")
    return json.loads((DATA_DIR / f"{env}.json").read_text(encoding="utf-8"))


def eb_examples(env: Literal["eb_alfred", "eb_habitat"], eval_set: str = "base") -> list[str]:
    """The in-context examples EmbodiedBench's evaluator loads for ``env`` / ``eval_set``."""
    data = eb_prompt_data(env)
    return (
        data["long_horizon_examples"]
        if env == "eb_alfred" and eval_set == "long_horizon"
        else data["examples"]
    )


def eb_system_prompt(
    env: Literal["eb_alfred", "eb_habitat"],
    action_names: Sequence[str],
    *,
    eval_set: str = "base",
    n_shots: int = EB_N_SHOTS,
    first_step: bool = True,
    important_rules: bool = True,
) -> str:
    """EmbodiedBench's formatted system prompt followed by the paper's Important Rules (``important_rules=False``:
    EmbodiedBench's alone).

    ``first_step`` picks EmbodiedBench's example heading: ``## Task Execution Example {i}:`` on the first planner
    call of an episode, ``## Task Execution Example  {i}:`` (two spaces) once there is a history.
    """
    if n_shots < 0:
        raise ValueError(f"n_shots must be >= 0, got {n_shots}")
    actions = "".join(
        f"\naction id {i}: {name}" + (", " if i < len(action_names) - 1 else "")
        for i, name in enumerate(action_names)
    )
    heading = "## Task Execution Example {}: \n {}" if first_step else "## Task Execution Example  {}: \n {}"
    examples = "\n\n".join(heading.format(i, x) for i, x in enumerate(eb_examples(env, eval_set)[:n_shots]))
    system = eb_prompt_data(env)["system_prompt"].format(len(action_names) - 1, actions, examples)
    return system + "\n" + IMPORTANT_RULES if important_rules else system


def eb_episode_text(
    env: Literal["eb_alfred", "eb_habitat"],
    instruction: str,
    action_names: Sequence[str],
    *,
    eval_set: str = "base",
    n_shots: int = EB_N_SHOTS,
    first_step: bool = True,
    important_rules: bool = True,
) -> str:
    """The prompt's opening, the same at every step of an episode (with a history, ``first_step=False``, from the
    second step on): :func:`eb_system_prompt` and the instruction."""
    system = eb_system_prompt(env, action_names, eval_set=eval_set, n_shots=n_shots, first_step=first_step,
                              important_rules=important_rules)  # fmt: skip
    return system + f"\n\n## Now the human instruction is: {instruction.rstrip('.')}."


def eb_embed_messages(
    observation: dict[str, Any],
    instruction: str,
    context: Sequence[MemoryEntry],
    action_names: Sequence[str],
    *,
    env: Literal["eb_alfred", "eb_habitat"],
    eval_set: str | None = None,
    n_shots: int = EB_N_SHOTS,
    important_rules: bool = True,
    image_first: bool = False,
) -> ChatPrompt:
    """The prefix of :func:`eb_action_messages` the embedding is pooled over: the episode text, the header and the
    current image. ``context`` is read only for whether it is empty (EmbodiedBench's example headings differ).

    With ``image_first`` it is the image, :func:`eb_span_text` (what the embedding pools, after the image) and the
    first sentence that follows it in the acting prompt, so that the span's last token tokenizes alike in both
    (a tokenizer may merge the span's last character with the characters after it).
    """
    eval_set = observation.get("eval_set", "base") if eval_set is None else eval_set
    if image_first:
        span = eb_span_text(observation, instruction, context, action_names, env=env, eval_set=eval_set,
                            n_shots=n_shots, important_rules=important_rules)  # fmt: skip
        after = HISTORY_HEADER if context else "\n" + FIRST_STEP.format(last=len(action_names) - 1).lstrip()
        content = [{"type": "image"}, {"type": "text", "text": span + after}]
        return [{"role": "user", "content": content}], [observation["head_rgb"]]
    text = eb_episode_text(env, instruction, action_names, eval_set=eval_set, n_shots=n_shots,
                           first_step=not context, important_rules=important_rules)  # fmt: skip
    # One text item: Gemma's chat template trims each item, which would glue the instruction to the header.
    content = [{"type": "text", "text": text + observation_header(observation, instruction)}, {"type": "image"}]
    return [{"role": "user", "content": content}], [observation["head_rgb"]]


def eb_span_text(
    observation: dict[str, Any],
    instruction: str,
    context: Sequence[MemoryEntry],
    action_names: Sequence[str],
    *,
    env: Literal["eb_alfred", "eb_habitat"],
    eval_set: str | None = None,
    n_shots: int = EB_N_SHOTS,
    important_rules: bool = True,
) -> str:
    """The text that opens the image-first prompt (``image_first=True``), whose end ends the embedding's span: the
    episode text, then the observation's description if it has one (``## Current observation: ...``; the
    EmbodiedBench adapters' is empty, so this is EmbodiedBench's own text)."""
    eval_set = observation.get("eval_set", "base") if eval_set is None else eval_set
    text = eb_episode_text(env, instruction, action_names, eval_set=eval_set, n_shots=n_shots,
                           first_step=not context, important_rules=important_rules)  # fmt: skip
    description = observation.get("description")
    return text + f"{HEADER_START} observation: {description}" if description else text


def eb_history(context: Sequence[MemoryEntry], action_names: Sequence[str]) -> str:
    """The memory as EmbodiedBench's action history, oldest first."""
    ids = {name: i for i, name in reversed(list(enumerate(action_names)))}  # the first of duplicates
    lines = []
    for entry in context:
        if entry.action in ids:
            lines.append(HISTORY_STEP.format(step=entry.step, action_id=ids[entry.action], name=entry.action,
                                             feedback=entry.feedback))  # fmt: skip
        else:
            lines.append(HISTORY_INVALID_STEP.format(step=entry.step, feedback=entry.feedback))
    return "".join(lines)


def eb_action_messages(
    observation: dict[str, Any],
    instruction: str,
    context: Sequence[MemoryEntry],
    action_names: Sequence[str],
    *,
    env: Literal["eb_alfred", "eb_habitat"],
    eval_set: str | None = None,
    n_shots: int = EB_N_SHOTS,
    context_images: int = 0,
    json_template: bool = True,
    important_rules: bool = True,
    image_first: bool = False,
) -> tuple[list[dict[str, Any]], list[Any]]:
    """EmbodiedBench's acting prompt ``M_a(O_c, I, c)`` as one user turn, and its images.

    Args:
        observation: the current observation ``O_c`` (``head_rgb`` uint8 ``H×W×3``).
        instruction: the episode's instruction ``I``.
        context: the memory entries handed to the agent (``MemoryBank.context()``), oldest first.
        action_names: this episode's action names; their positions are the action ids.

    Keyword Args:
        env: ``"eb_alfred"`` or ``"eb_habitat"``: whose system prompt and examples.
        eval_set: the EmbodiedBench subset (ALFRED's ``long_horizon`` has its own examples); ``None`` reads
            ``observation["eval_set"]``, which the EmbodiedBench adapters set.
        n_shots: in-context examples shown (EmbodiedBench's ``n_shots``).
        context_images: also show the images of the last ``k`` kept observations; 0 shows none.
        json_template: append EmbodiedBench's JSON description (for a model served without a JSON schema).
        important_rules: put the paper's Important Rules after EmbodiedBench's guidelines.
        image_first: the current image before all text, as EmbodiedBench sends it; the header then only
            describes the observation (:func:`eb_span_text`).

    Returns:
        ``(messages, images)`` as ``prompts.action_messages``: the content is ``[episode text and header, current
        image, history and closing (or history, context images with their step labels, closing)]``
        (``image_first``: ``[current image, episode text, description, history and closing in one item, ...]``),
        images are ``[O_c's image, context images oldest first]``.

    Examples:
        >>> messages, images = eb_action_messages(obs, "Put a mug in the sink", [], names, env="eb_alfred")  # doctest: +SKIP
    """
    if not action_names:
        raise ValueError("action_names is empty; the agent needs at least one action to choose from")
    if context_images < 0:
        raise ValueError(f"context_images must be >= 0, got {context_images}")
    eval_set = observation.get("eval_set", "base") if eval_set is None else eval_set
    instruction = instruction.rstrip(".")  # as process_prompt
    last = len(action_names) - 1
    text = ""  # what follows the current image
    if context:
        text = HISTORY_HEADER + eb_history(context, action_names)
        closing = LATER_STEP.format(instruction=instruction, last=last)
    else:
        closing = FIRST_STEP.format(last=last)
    if json_template:
        closing += EB_JSON_TEMPLATE
    content = eb_embed_messages(observation, instruction, context, action_names, env=env, eval_set=eval_set,
                                n_shots=n_shots, important_rules=important_rules)[0][0]["content"]  # fmt: skip
    shown = list(context[-context_images:]) if context_images and context else []
    if shown:
        # Chat templates join adjacent items with no separator, so each text item carries its own newlines.
        lead = text + "\n\n## Images of your last remembered observations:"
        for entry in shown:
            content += [{"type": "text", "text": f"{lead}\nStep {entry.step}:"}, {"type": "image"}]
            lead = ""
        content.append({"type": "text", "text": "\n" + closing.lstrip()})
    else:
        # EB's history opens with its own "\n\n The action history:"; its first-step request with a space.
        content.append({"type": "text", "text": text + closing if context else "\n" + closing.lstrip()})
    if image_first:  # [text and header, image, rest, ...] -> [image, text and description + rest, ...]
        span = eb_span_text(observation, instruction, context, action_names, env=env, eval_set=eval_set,
                            n_shots=n_shots, important_rules=important_rules)  # fmt: skip
        content = [{"type": "image"}, {"type": "text", "text": span + content[2]["text"]}, *content[3:]]
    images = [observation["head_rgb"]] + [entry.observation["head_rgb"] for entry in shown]
    return [{"role": "user", "content": content}], images
