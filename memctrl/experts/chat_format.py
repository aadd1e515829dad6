"""The chat-completions wire format of ``expert.kind: openai`` (api.py): EmbodiedBench's output schema as
``response_format``, MemCtrl's prompts as OpenAI messages (images as PNG data URLs), and the assistant's text read
out of a response body."""

from __future__ import annotations

import base64
import io
import json
from collections.abc import Sequence
from typing import Any

import numpy as np
from PIL import Image

# EmbodiedBench's vlm_generation_guide as standard JSON Schema: EmbodiedBench writes `"type": "json_object"`,
# which is not a JSON Schema type and is refused by schema-guided decoders such as vLLM's.
EB_RESPONSE_SCHEMA: dict[str, Any] = {
    "type": "object",
    "properties": {
        "visual_state_description": {
            "type": "string",
            "description": "Description of current state from the visual image",
        },
        "reasoning_and_reflection": {
            "type": "string",
            "description": "summarize the history of interactions and any available environmental feedback. "
            "Additionally, provide reasoning as to why the last action or plan failed and did not finish the task",
        },
        "language_plan": {
            "type": "string",
            "description": "The list of actions to achieve the user instruction. Each action is started by the step "
            "number and the action name",
        },
        "executable_plan": {
            "type": "array",
            "description": "A list of actions needed to achieve the user instruction, with each action having an "
            "action ID and a name. Do not output empty list.",
            "items": {
                "type": "object",
                "properties": {
                    "action_id": {
                        "type": "integer",
                        "description": "The action ID to select from the available actions given by the prompt",
                    },
                    "action_name": {"type": "string", "description": "The name of the action"},
                },
                "required": ["action_id", "action_name"],
            },
        },
    },
    "required": ["visual_state_description", "reasoning_and_reflection", "language_plan", "executable_plan"],
}
RESPONSE_FORMAT = {
    "type": "json_schema",
    "json_schema": {"name": "embodied_planning", "schema": EB_RESPONSE_SCHEMA},
}


def image_data_url(rgb: np.ndarray) -> str:
    """A ``data:image/png;base64,...`` URL of a uint8 ``H×W×3`` image."""
    buffer = io.BytesIO()
    Image.fromarray(np.asarray(rgb, dtype=np.uint8)).save(buffer, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode("ascii")


def openai_messages(messages: list[dict[str, Any]], images: Sequence[np.ndarray]) -> list[dict[str, Any]]:
    """``prompts``' messages with their ``{"type": "image"}`` placeholders replaced by image data URLs, in order."""
    pending = iter(images)
    out = []
    for message in messages:
        content = [
            {"type": "image_url", "image_url": {"url": image_data_url(next(pending))}}
            if part["type"] == "image"
            else part
            for part in message["content"]
        ]
        out.append({**message, "content": content})
    return out


def chat_content(data: bytes) -> str:
    """The assistant's text in a chat-completions body (``""`` for null content, a refusal).

    Raises ``ValueError`` saying what the body is instead: not JSON, or JSON without ``choices[0].message``.
    """
    try:
        completion = json.loads(data)
    except ValueError as err:  # JSONDecodeError and UnicodeDecodeError
        raise ValueError(f"a body that is not JSON ({err}): {data[:200]!r}") from None
    try:
        message = completion["choices"][0]["message"]
        content = message.get("content")
    except (KeyError, IndexError, TypeError, AttributeError):
        raise ValueError(f"JSON without choices[0].message: {json.dumps(completion)[:200]}") from None
    if content is not None and not isinstance(content, str):
        raise ValueError(
            f"choices[0].message.content that is a {type(content).__name__}, not a string or null"
        )
    return content or ""
