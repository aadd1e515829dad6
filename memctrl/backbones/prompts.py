"""Prompts for a frozen MLLM agent, in EmbodiedBench's shape with the paper's changes.

EmbodiedBench's ``VLMPlanner`` (``planner/vlm_planner.py`` at b247936) sends one user turn per planner call: a system prompt
(who the robot is, what each skill does and when it is valid, the numbered action list ``action id i: <name>``,
guidelines), the instruction, the action history (``Step i, action id k, <name>, env feedback: ...``) and a request
for its JSON (``visual_state_description``, ``reasoning_and_reflection``, ``language_plan``, ``executable_plan``).
Local models get no JSON-schema decoding, so the format description EmbodiedBench appends for such models is
always included here (its issue #7: Qwen2.5-VL returns empty plans without it).

What MemCtrl changes (paper, section "MLLM Prompts & Decoder Modifications"):

* the "Important Rules" block (:data:`IMPORTANT_RULES`, verbatim);
* the history is the memory: only the steps the gate kept, each with what the agent saw there (its description),
  the action and the env feedback; optionally the images of the last ``k`` kept observations.

Layout of the user turn, and why: ``[episode text and header, current image, body text, (context images,
closing text)]``. The episode text (:func:`episode_text`: the system prompt with this episode's skills and action
list, then the instruction) is the same at every step of an episode, so it comes first: ``HFBackbone`` computes its
KV cache once per episode and reuses it (``prefix_cache``, ``memctrl.backbones.prefix_cache``). The header (the
current observation's description, in the same text item: Gemma's chat template trims each item, which would
glue the two together) and the current image come next, then what changes with the memory. With
causal attention the prompt's hidden states up to the end of the current image therefore depend on ``(O_c, I)``
and the episode's action names only, so the embedding the memory head reads (pooled over that span, see
``memctrl.backbones.hf``) is the same whether it comes from the acting prompt or from :func:`embed_messages`
(given the same action names), and the image's special tokens make that span tokenize identically in both.

Two prompt styles (``HFBackbone(prompt=...)``): ``"full"`` is the EmbodiedBench-shaped prompt above; the short
``"compact"`` and ``"lean"`` ones live in compact_prompts.py, to which the functions here dispatch on ``style``.
Their layout puts the memory right after the current image. The full prompt does that only with
``memory_first=True`` (``HFBackbone``'s ``embedding_span="context"``, whose embedding pools up to the end of the
memory block, so it reads ``(O_c, I, c)`` and still nothing that follows). ``describe_observation=False`` leaves the current observation's
description out of the header (the context's entries keep theirs: they are the memory's only record of what was
seen), so the agent must read the current view from the image.

Every function here is pure: messages use ``{"type": "image"}`` placeholders and the images (uint8 ``H×W×3``
arrays, in placeholder order) are returned next to them for the processor.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from memctrl.backbones.compact_prompts import (
    COMPACT_STYLES,
    ChatPrompt,
    compact_header,
    compact_lead,
    compact_memory_block,
    compact_messages,
)
from memctrl.memory import MemoryEntry

PROMPT_STYLES = ("full", *COMPACT_STYLES)
HEADER_START = "\n\n## Current"  # the full-style header's opening, which ends the episode text

ROLE = (
    "## You are a robot operating in a home. Given a task, you must accomplish the task using a defined set of "
    "actions to achieve the desired outcome."
)

# The paper's addition to EmbodiedBench's prompt, verbatim.
IMPORTANT_RULES = (
    "**Important Rules**:\n"
    "The action_id must be picked from the available ids provided above.\n"
    "Make sure the action_id matches the corresponding action_name.\n"
    "A valid path is guaranteed to exist. If the image does not contain the required object for completing the "
    "task, you may have to navigate there."
)

# Each action set's skill descriptions ("Action Descriptions and Validity Rules"), registered by the env package
# that defines the actions (register_skill_rules) and keyed by the action-name prefixes each entry describes; the
# core defines none. An episode's prompt shows the entries of the registered table that describes the most of its
# action names (ties: the first table by name), in that table's order, for the skills that occur.
SKILL_RULES: dict[str, dict[tuple[str, ...], str]] = {}


def register_skill_rules(name: str, rules: Mapping[tuple[str, ...], str]) -> None:
    """Register ``rules`` (action-name prefixes → the sentence describing them) as action set ``name``'s."""
    SKILL_RULES[name] = dict(rules)


GUIDELINES = (
    "## Guidelines\n"
    "1. **Output Plan**: Do not output an empty plan. A plan has at most 20 actions.\n"
    "2. **Visibility**: An object you cannot see may have to be found first: go where you saw it, or explore.\n"
    "3. **Action Validity**: The action name and its action id must match. Avoid actions that break the validity "
    "rules above.\n"
    "4. **No Repeated Sequences**: Do not repeat an action or a sequence of actions that did not lead to success; "
    "change the plan instead.\n"
    "5. **Reflection on Memory and Feedback**: Use your memory and the environment's feedback to improve the plan. "
    "If the last action was invalid, reason about why (a broken rule, a missing earlier action) and adjust."
)

# EmbodiedBench's JSON description for models without schema-constrained decoding (planner_utils.template).
JSON_FORMAT = (
    "The output json format should be {'visual_state_description': str, 'reasoning_and_reflection': str, "
    "'language_plan': str, 'executable_plan': List[{'action_id': int, 'action_name': str}, ...]}\n"
    "The fields in the above JSON serve these purposes:\n"
    "1. visual_state_description describes the current state seen in the image,\n"
    "2. reasoning_and_reflection summarizes your memory and the environment's feedback, and reasons about why the "
    "last action or plan failed and did not finish the task,\n"
    "3. language_plan lists the actions that achieve the instruction, each starting with its step number and "
    "action name,\n"
    "4. executable_plan is the list of actions that achieve the instruction, each with its action id and name,\n"
    "5. keep your plan efficient and concise.\n"
    "!!! Do not output anything other than the above JSON, and do not wrap it in ```json and ```!!!"
)


def format_action_list(action_names: Sequence[str]) -> str:
    """EmbodiedBench's numbered action list: ``"\\naction id 0: <name>, \\naction id 1: <name>"``."""
    return ", ".join(f"\naction id {i}: {name}" for i, name in enumerate(action_names))


def describe_skills(action_names: Sequence[str]) -> str:
    """The "Action Descriptions and Validity Rules" block for the skills that occur in ``action_names``."""

    def described(rules: Mapping[tuple[str, ...], str]) -> int:
        return sum(any(name.startswith(prefixes) for prefixes in rules) for name in action_names)

    tables = [SKILL_RULES[name] for name in sorted(SKILL_RULES)]
    rules = max(tables, key=described) if tables else {}
    lines = [
        f"• {text}"
        for prefixes, text in rules.items()
        if any(name.startswith(prefixes) for name in action_names)
    ]
    lines.append("• An action that is not valid now fails, and the environment's feedback says why.")
    return "## Action Descriptions and Validity Rules\n" + "\n".join(lines)


def render_context(context: Sequence[MemoryEntry]) -> str:
    """The kept steps, oldest first: what the agent saw at each, the action it took and the env's feedback.

    Each entry renders as ``Step {step}, observation: {description}`` (when the observation has a description)
    followed by ``Step {step}, action: {action}, env feedback: {feedback}``.
    """
    lines = []
    for entry in context:
        description = entry.observation.get("description")
        if description:
            lines.append(f"Step {entry.step}, observation: {description}")
        lines.append(f"Step {entry.step}, action: {entry.action}, env feedback: {entry.feedback}")
    return "\n".join(lines)


def observation_header(
    observation: dict[str, Any], instruction: str, *, style: str = "full", describe_observation: bool = True
) -> str:
    """The text right before the current image.

    ``"full"``: the current observation's description (the instruction is in the episode text before it, see
    :func:`episode_text`). ``"compact"`` opens with :func:`compact_lead` (role and instruction) and gives the step
    number (:func:`~memctrl.backbones.compact_prompts.compact_header`).
    """
    _check_style(style)
    description = observation.get("description") if describe_observation else None
    if style in COMPACT_STYLES:
        return compact_header(observation, instruction, style, description)
    if description:
        return f"{HEADER_START} observation: {description}\n## Current view:"
    return f"{HEADER_START} view:"


def memory_block(context: Sequence[MemoryEntry], style: str = "full") -> str:
    """The memory as the text item that follows the current image in the compact prompt (and in the full one with
    ``memory_first``); it is never empty, so an empty memory is stated, not left out. It ends with a newline and
    the text after it starts with a word: byte-level BPE then splits the prompt at the memory's end the same way
    whatever follows, so a span ending there tokenizes alike in the acting and the embedding prompt."""
    _check_style(style)
    if style in COMPACT_STYLES:
        return compact_memory_block(context)
    if not context:
        return "\n\n## Your memory: empty.\n"
    return (
        "\n\n## Your memory (the steps you chose to remember, oldest first):\n"
        + render_context(context)
        + "\n"
    )


def episode_text(instruction: str, action_names: Sequence[str]) -> str:
    """The full prompt's opening, the same at every step of an episode: :func:`system_prompt` and the instruction."""
    return system_prompt(action_names) + f"\n\n## Now the human instruction is: {instruction.rstrip('.')}."


def system_prompt(action_names: Sequence[str]) -> str:
    """EmbodiedBench's system prompt shape for ``action_names``, with the paper's Important Rules."""
    return "\n\n".join(
        [
            ROLE,
            describe_skills(action_names),
            f"## The available action id (0 ~ {len(action_names) - 1}) and action names are: "
            f"{format_action_list(action_names)}.",
            GUIDELINES,
            IMPORTANT_RULES,
        ]
    )


def action_messages(
    observation: dict[str, Any],
    instruction: str,
    context: Sequence[MemoryEntry],
    action_names: Sequence[str],
    *,
    context_images: int = 0,
    style: str = "full",
    describe_observation: bool = True,
    memory_first: bool = False,
) -> ChatPrompt:
    """The acting prompt ``M_a(O_c, I, c)`` as one user turn, and its images.

    Args:
        observation: the current observation ``O_c`` (``head_rgb`` uint8 ``H×W×3``; ``description`` if any).
        instruction: the episode's instruction ``I``.
        context: the memory entries handed to the agent (``MemoryBank.context()``), oldest first.
        action_names: this episode's action names; their positions are the action ids.

    Keyword Args:
        context_images: also show the images of the last ``k`` kept observations (EmbodiedBench's
            ``multistep``); 0 shows none. Full style only.
        style: ``"full"`` (EmbodiedBench's shape), ``"compact"`` or ``"lean"`` (:func:`compact_messages`).
        describe_observation: put the current observation's description in the header.
        memory_first: full style: move the memory (:func:`memory_block`) to right after the current image, so a
            span ending there reads ``(O_c, I, c)``; the compact style always has it there.

    Returns:
        ``(messages, images)``: images are ``[O_c's image, then the context images oldest first]``.
    """
    if not action_names:
        raise ValueError("action_names is empty; the agent needs at least one action to choose from")
    if context_images < 0:
        raise ValueError(f"context_images must be >= 0, got {context_images}")
    _check_style(style)
    if style in COMPACT_STYLES:
        if context_images:
            raise ValueError(
                f"context_images is a full-style option; the {style} prompt shows no context images"
            )
        return compact_messages(
            observation, instruction, context, action_names, describe_observation=describe_observation,
            style=style,
        )  # fmt: skip
    instruction = instruction.rstrip(".")
    last = len(action_names) - 1
    body = ""  # what follows the current image (and the memory block, with memory_first)
    if context and not memory_first:
        body = "\n\n## Your memory (the steps you chose to remember, oldest first):\n" + render_context(
            context
        )
    if context:
        closing = (
            f"Considering your memory and the current image state, to achieve the human instruction: "
            f"'{instruction}', you are supposed to output in json. You need to describe current visual state from "
            f"the image, summarize your memory and environment feedback and reason why the last action or plan "
            f"failed and did not finish the task, output your new plan to achieve the goal from current state. At "
            f"the end, output the executable plan with action ids (0 ~ {last}) from the available actions."
        )
    else:
        closing = (
            f"You are supposed to output in json. You need to describe current visual state from the image, "
            f"output your reasoning steps and plan. At the end, output the action id (0 ~ {last}) from the "
            f"available actions to execute."
        )
    closing += "\n\n" + JSON_FORMAT
    shown = list(context[-context_images:]) if context_images and context else []
    content = embed_messages(
        observation, instruction, context if memory_first else None, action_names=action_names,
        describe_observation=describe_observation,
    )[0][0]["content"]  # fmt: skip
    if shown:
        # Chat templates join adjacent items with no separator, so each text item carries its own newlines.
        text = ("" if memory_first else body + "\n\n") + "## Images of your last remembered observations:"
        for entry in shown:
            content += [{"type": "text", "text": f"{text}\nStep {entry.step}:"}, {"type": "image"}]
            text = ""
        content.append({"type": "text", "text": "\n" + closing})
    else:
        # After the memory block (which ends with a newline) the text starts with a word, see memory_block.
        content.append({"type": "text", "text": closing if memory_first else body + "\n\n" + closing})
    images = [observation["head_rgb"]] + [entry.observation["head_rgb"] for entry in shown]
    return [{"role": "user", "content": content}], images


def embed_messages(
    observation: dict[str, Any],
    instruction: str,
    context: Sequence[MemoryEntry] | None = None,
    *,
    action_names: Sequence[str] | None = None,
    style: str = "full",
    describe_observation: bool = True,
) -> ChatPrompt:
    """The prefix of :func:`action_messages` that the embedding is pooled over: (full style) the episode text, then
    the header and current image, and the memory block too when ``context`` is given (``embedding_span="context"``;
    the acting prompt must then place the memory first).

    The full style's episode text holds the action list, so it needs the episode's ``action_names``; the compact
    style ignores them (its action names follow the memory).
    """
    header = observation_header(
        observation, instruction, style=style, describe_observation=describe_observation
    )
    if style == "full":
        if not action_names:
            raise ValueError(
                "the full prompt opens with the episode's action list, so its embedding needs action_names "
                "(the episode's language_skill_set); got none"
            )
        header = episode_text(instruction, action_names) + header
    content: list[dict[str, Any]] = [{"type": "text", "text": header}, {"type": "image"}]
    if context is not None:
        content.append({"type": "text", "text": memory_block(context, style)})
    return [{"role": "user", "content": content}], [observation["head_rgb"]]


def keep_messages(
    observation: dict[str, Any],
    instruction: str,
    context: Sequence[MemoryEntry],
    *,
    style: str = "full",
    describe_observation: bool = True,
) -> ChatPrompt:
    """The μ_Simple question: should the current observation be stored in memory? (answer: yes or no).

    The paper's simple baseline queries the MLLM itself for ``b`` instead of training a head. The compact prompt
    starts with the same header and image as :func:`action_messages`; the full one opens with its own
    episode-constant text (role, what the memory is, the instruction), then the header, the image, the memory
    and the question.
    """
    header = observation_header(
        observation, instruction, style=style, describe_observation=describe_observation
    )
    if style in COMPACT_STYLES:
        body = memory_block(context, style) + (
            "Only stored observations are shown to you later. Should the current observation be stored in "
            "memory? Answer yes or no."
        )
        content = [{"type": "text", "text": header}, {"type": "image"}, {"type": "text", "text": body}]
        return [{"role": "user", "content": content}], [observation["head_rgb"]]
    lead = (
        f"{ROLE}\n\nYou keep a memory of past observations. Only the observations you store are shown to you "
        f"at later steps, and your memory holds only a few, so store an observation only if it will help you "
        f"carry out the instruction later (for example, it shows an object or a door you will need)."
        f"\n\nThe human instruction is: {instruction.rstrip('.')}."
    )
    body = "\n\n## Your memory (oldest first):\n" + render_context(context) if context else ""
    body += "\n\nShould the current observation be stored in your memory? Answer with one word: yes or no."
    content = [{"type": "text", "text": lead + header}, {"type": "image"}, {"type": "text", "text": body}]
    return [{"role": "user", "content": content}], [observation["head_rgb"]]


def episode_lead(messages: list[dict[str, Any]], instruction: str, style: str) -> str:
    """The opening text of a prompt from this module or ``eb_prompts`` that stays the same through an episode
    (what ``HFBackbone`` caches): the first text item up to the header, or the compact :func:`compact_lead`."""
    if style in COMPACT_STYLES:
        return compact_lead(instruction, style)
    text = messages[0]["content"][0]["text"]
    return text[: text.rfind(HEADER_START)]


def _check_style(style: str) -> None:
    if style not in PROMPT_STYLES:
        raise ValueError(f"prompt style {style!r} is not supported; valid: {PROMPT_STYLES}")
