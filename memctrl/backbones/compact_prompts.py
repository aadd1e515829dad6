"""The short prompt styles (``HFBackbone(prompt="compact" | "lean")``), beside the EmbodiedBench-shaped "full" one
in prompts.py, which dispatches to this module on the style.

``"compact"`` (:data:`COMPACT_ROLE`) is a short prompt any model can use, sized for small agents trained here
(``memctrl.agent``): a role line, the instruction, the step number and the observation's description, the current
image, the memory as a history (:func:`render_history`), the action names and a one-line answer format
(``executable_plan: [<action name>]``, which ``decode_plan`` decodes by name). Its layout is the one the trained
agent learnt (unchanged): the header and image first, the memory right after the image; its episode-constant lead
is only the role line and the instruction (:func:`compact_lead`). ``"lean"`` is the compact prompt less its three
constant lines (the role line, the action names and the answer format): the format a model trained here learns
(``memctrl.agent``), which it needs no telling; it halves a training row with the agent's phrase tokens
(``notes``: docs/agent.md).

Every function here is pure: messages use ``{"type": "image"}`` placeholders and the images (uint8 ``H×W×3``
arrays, in placeholder order) are returned next to them for the processor.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Any

import numpy as np

from memctrl.memory import MemoryEntry

# A chat (list of messages with image placeholders) and its images, in placeholder order.
ChatPrompt = tuple[list[dict[str, Any]], list[np.ndarray]]

COMPACT_STYLES = ("compact", "lean")  # lean = compact less its role, action-list and reply lines
COMPACT_ROLE = "You are a robot in a house of rooms. Choose the next action for the instruction."
COMPACT_ANSWER = "executable_plan: [{action}]"  # decode_plan reads the bracketed name


def compact_lead(instruction: str, style: str = "compact") -> str:
    """The short prompts' opening, the same at every step of an episode: the role line (compact only) and the
    instruction."""
    task = f"Instruction: {instruction.rstrip('.')}."
    return task if style == "lean" else f"{COMPACT_ROLE}\n{task}"


def compact_header(observation: dict[str, Any], instruction: str, style: str, description: str | None) -> str:
    """The text right before the current image: :func:`compact_lead` (role and instruction), the step number
    (``observation["env_step"]``, which the full prompt leaves to the memory's step labels) and ``description``."""
    text = compact_lead(instruction, style)
    if "env_step" in observation:
        text += f"\nStep {observation['env_step']}."
    if description:
        text += f"\nObservation: {description}"
    return text + "\nView:"


def render_history(context: Sequence[MemoryEntry]) -> str:
    """The compact style's memory: one line per kept step, oldest first,
    ``Step {step}: {description} Action: {action}. {feedback}``."""
    lines = []
    for entry in context:
        description = entry.observation.get("description")
        seen = f" {description}" if description else ""
        lines.append(f"Step {entry.step}:{seen} Action: {entry.action}. {entry.feedback}")
    return "\n".join(lines)


def compact_memory_block(context: Sequence[MemoryEntry]) -> str:
    """The memory as the text item that follows the current image (see ``prompts.memory_block``)."""
    return ("\nMemory (oldest first):\n" + render_history(context) if context else "\nMemory: empty.") + "\n"


def compact_messages(
    observation: dict[str, Any],
    instruction: str,
    context: Sequence[MemoryEntry],
    action_names: Sequence[str],
    *,
    describe_observation: bool = True,
    style: str = "compact",
) -> ChatPrompt:
    """The compact acting prompt: ``[header, current image, memory, actions, answer format, restated task]``;
    ``style="lean"`` leaves out the role line, the actions and the answer format.

    The instruction and the current observation's description are restated last, right before the answer: the
    header must come first (the embedding span), but a small model trained from scratch finds what sits a fixed
    distance before its answer long before it learns to look things up hundreds of tokens back (with rotary
    positions, attending "k tokens back" is one head; finding "the tokens after 'Instruction:'" needs an
    induction circuit). Measured on val: docs/agent.md.
    """
    if style not in COMPACT_STYLES:
        raise ValueError(f"compact prompt style {style!r} is not supported; valid: {COMPACT_STYLES}")
    description = observation.get("description") if describe_observation else None
    tail = ""
    if style != "lean":
        tail = (
            f"Actions: {', '.join(action_names)}.\n"
            f"Reply with the next action in this format: {COMPACT_ANSWER.format(action='action name')}\n"
        )
    if description:
        tail += f"Now: {description}\n"
    tail += f"Instruction: {instruction.rstrip('.')}."
    content = [
        {"type": "text", "text": compact_header(observation, instruction, style, description)},
        {"type": "image"},
        {"type": "text", "text": compact_memory_block(context)},
        {"type": "text", "text": tail},
    ]
    return [{"role": "user", "content": content}], [observation["head_rgb"]]


# A reasoned answer (:func:`compact_answer`) as the agent's decoded reply reads, whatever spaces the tokenizer put
# around ``:`` and ``.``: the goal, the sighting clause when there is one, then the plan.
_REASONED = re.compile(r"\s*goal\s*:\s*(?P<goal>.*?)\s*\.\s*(?:seen\s+at\s+step\s+(?P<seen>\d+)\s*\.\s*)?executable_plan")


def stated_goal(text: str) -> str | None:
    """The goal a reasoned :func:`compact_answer` states (``"explore"``, ``"pick up the red ball"``); None when it
    states none."""
    match = _REASONED.match(text)
    return match["goal"] if match else None


def stated_sighting(text: str) -> int | None:
    """The step a reasoned :func:`compact_answer` says its goal's object was seen at; None when it says none."""
    match = _REASONED.match(text)
    return int(match["seen"]) if match and match["seen"] is not None else None


def compact_answer(action: str, goal: str | None = None, seen: int | None = None) -> str:
    """The reply the compact prompt asks for (what an agent trained on it says); with a ``goal``, a short
    reasoning step first (``goal: pick up the red ball. executable_plan: [...]``), as EmbodiedBench's answer
    reasons before its ``executable_plan``; with ``seen`` too, the step at which the goal's object was last seen
    (``goal: pick up the red ball. seen at step 3. executable_plan: [...]``: the current step when it is in view,
    else the memory entry that shows it)."""
    answer = COMPACT_ANSWER.format(action=action)
    if not goal:
        return answer
    return f"goal: {goal}. seen at step {seen}. {answer}" if seen is not None else f"goal: {goal}. {answer}"
