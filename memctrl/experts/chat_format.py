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

from memctrl.backbones.json_schema import EB_PLAN_SCHEMA

# EmbodiedBench's vlm_generation_guide as standard JSON Schema (one copy, beside the decoder that holds local
# models to it): EmbodiedBench writes `"type": "json_object"`, which is not a JSON Schema type and is refused by
# schema-guided decoders such as vLLM's.
EB_RESPONSE_SCHEMA: dict[str, Any] = EB_PLAN_SCHEMA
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
