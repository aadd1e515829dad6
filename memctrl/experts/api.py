"""``expert.kind: openai``: any OpenAI-compatible chat-completions endpoint as the expert (GPT-4o as in the paper,
or a local vLLM / lmdeploy server).

Each planner call is one user turn built by ``memctrl.backbones.prompts.action_messages`` (EmbodiedBench's prompt
shape, with the paper's Important Rules), the image sent as a PNG data URL, and EmbodiedBench's output schema as
``response_format``. The response is decoded by action name (``decode_plan``); a response that gives no
executable action makes ``act`` return ``""``, which the env counts as an invalid action.

What a run costs and what it leaves behind:

* **Key.** Read from the environment variable named by ``api_key_env`` and sent only in the ``Authorization``
  header; it is not stored in the cache, logged, or put in error messages (server error bodies are redacted).
* **Cache.** Every answer is stored under ``cache_dir`` as ``<sha256>.json`` = ``{"model", "content"}``, keyed by
  the model, the messages and the generation settings, so a rerun of the same episodes sends no request.
* **Retries.** HTTP 429, 5xx, timeouts and dropped connections are retried with exponential backoff
  (``retry_base_delay_s · 2^attempt``, at least the server's ``Retry-After``); other errors raise
  ``APIRequestError`` at once. Each request has ``timeout_s``.
* **Budget.** At most ``max_requests`` HTTP requests per expert (retries included; cache hits are free); one more
  raises ``RequestBudgetExceeded``.
"""

from __future__ import annotations

import base64
import hashlib
import http.client
import io
import json
import logging
import os
import time
import urllib.error
import urllib.request
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from memctrl.backbones.prompts import action_messages
from memctrl.experts.base import PlanningExpert
from memctrl.memory import MemoryEntry

logger = logging.getLogger(__name__)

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


class RequestBudgetExceeded(RuntimeError):
    """The expert used up its ``max_requests`` HTTP requests."""


class APIRequestError(RuntimeError):
    """The endpoint refused a request, kept failing after every retry, or did not speak chat-completions."""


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


class ChatCompletionsClient:
    """``POST {base_url}/chat/completions`` with a disk cache, retries, a timeout and a request budget.

    Keyword Args:
        base_url: the API root, e.g. ``https://api.openai.com/v1`` or ``http://localhost:8000/v1``.
        model: the model name sent with each request.
        cache_dir: where answers are cached.
        api_key_env: the environment variable holding the key; ``""`` sends no key (a local server).
        max_requests: HTTP requests allowed (retries included).
        timeout_s: seconds per request.
        max_retries: retries of one request after a 429, a 5xx, a timeout or a dropped connection.
        retry_base_delay_s: the first backoff delay; it doubles with each retry.
        temperature: sampling temperature (EmbodiedBench uses 0).
        max_tokens: the most tokens per answer (EmbodiedBench uses 2048).
        response_format: the ``response_format`` sent; ``None`` sends none.
    """

    def __init__(
        self,
        *,
        base_url: str,
        model: str,
        cache_dir: str | Path,
        api_key_env: str = "OPENAI_API_KEY",
        max_requests: int = 1000,
        timeout_s: float = 60.0,
        max_retries: int = 5,
        retry_base_delay_s: float = 1.0,
        temperature: float = 0.0,
        max_tokens: int = 2048,
        response_format: dict[str, Any] | None = RESPONSE_FORMAT,
    ) -> None:
        if api_key_env:
            if api_key_env not in os.environ:
                raise ValueError(
                    f"the environment variable {api_key_env!r} named by api_key_env is not set: export the API key "
                    f"there, or set api_key_env to '' for a server without authentication"
                )
            self._api_key: str | None = os.environ[api_key_env]
        else:
            self._api_key = None
        if max_requests < 0 or max_retries < 0:
            raise ValueError(
                f"max_requests and max_retries must be >= 0, got {max_requests} and {max_retries}"
            )
        self.url = base_url.rstrip("/") + "/chat/completions"
        self.model = model
        self.cache_dir = Path(cache_dir)
        self.max_requests = max_requests
        self.timeout_s = timeout_s
        self.max_retries = max_retries
        self.retry_base_delay_s = retry_base_delay_s
        self.generation = {"temperature": temperature, "max_tokens": max_tokens}
        if response_format is not None:
            self.generation["response_format"] = response_format
        self.requests_made = 0
        self.cache_hits = 0

    def complete(self, messages: list[dict[str, Any]]) -> str:
        """The assistant's text for ``messages`` (``""`` when it sent none), from the cache or the endpoint."""
        body = {"model": self.model, "messages": messages, **self.generation}
        encoded = json.dumps(body, sort_keys=True).encode("utf-8")
        path = self.cache_dir / f"{hashlib.sha256(encoded).hexdigest()}.json"
        if path.is_file():
            self.cache_hits += 1
            return json.loads(path.read_text(encoding="utf-8"))["content"]
        content = self._content(self._post(encoded))
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps({"model": self.model, "content": content}), encoding="utf-8")
        tmp.replace(path)  # atomic: an interrupted run never leaves a half-written answer behind
        return content

    def _post(self, body: bytes) -> bytes:
        headers = {"Content-Type": "application/json"}
        if self._api_key is not None:
            headers["Authorization"] = f"Bearer {self._api_key}"
        last_error = ""
        for attempt in range(self.max_retries + 1):
            if self.requests_made >= self.max_requests:
                raise RequestBudgetExceeded(
                    f"the expert's budget of {self.max_requests} HTTP requests to {self.url} is used up "
                    f"({self.cache_hits} answers came from the cache); raise expert.max_requests, or rerun to "
                    f"reuse the cache in {self.cache_dir}"
                )
            self.requests_made += 1
            request = urllib.request.Request(self.url, data=body, headers=headers, method="POST")
            retry_after = 0.0
            try:
                with urllib.request.urlopen(request, timeout=self.timeout_s) as response:
                    return response.read()
            except urllib.error.HTTPError as err:
                detail = self._redact(err.read()[:500].decode("utf-8", errors="replace"))
                if err.code != 429 and err.code < 500:
                    raise APIRequestError(f"{self.url} answered HTTP {err.code}: {detail}") from None
                last_error = f"HTTP {err.code}: {detail}"
                retry_after = _seconds(err.headers.get("Retry-After"))
            except TimeoutError:
                last_error = f"no answer within timeout_s={self.timeout_s}"
            except urllib.error.URLError as err:
                last_error = f"connection failed: {err.reason}"
            except (ConnectionError, http.client.HTTPException) as err:
                last_error = f"connection dropped: {err!r}"
            if attempt < self.max_retries:
                delay = max(self.retry_base_delay_s * 2**attempt, retry_after)
                logger.warning(
                    "%s: %s; retry %d/%d in %.2fs", self.url, last_error, attempt + 1, self.max_retries, delay
                )
                time.sleep(delay)
        raise APIRequestError(f"{self.url} failed {self.max_retries + 1} times; last error: {last_error}")

    def _content(self, payload: bytes) -> str:
        try:
            content = json.loads(payload)["choices"][0]["message"]["content"]
        except (json.JSONDecodeError, KeyError, IndexError, TypeError) as err:
            raise APIRequestError(
                f"{self.url} did not answer in the chat-completions format (choices[0].message.content): "
                f"{self._redact(payload[:300].decode('utf-8', errors='replace'))!r}"
            ) from err
        return content or ""  # null content (a refusal): no plan, an invalid action

    def _redact(self, text: str) -> str:
        return text.replace(self._api_key, "[redacted]") if self._api_key else text


def _seconds(retry_after: str | None) -> float:
    """``Retry-After`` in seconds; 0 when absent or an HTTP date (the exponential backoff applies then)."""
    try:
        return float(retry_after or 0.0)
    except ValueError:
        return 0.0


class OpenAIExpert(PlanningExpert):
    """An OpenAI-compatible chat-completions model as the expert; see the module docstring.

    Keyword Args:
        base_url, model, cache_dir, api_key_env, max_requests, timeout_s, max_retries, retry_base_delay_s,
        temperature, max_tokens: as for ``ChatCompletionsClient``.

    Examples:
        >>> expert = OpenAIExpert(base_url="https://api.openai.com/v1", model="gpt-4o-2024-08-06",
        ...                       cache_dir="outputs/expert/cache")  # doctest: +SKIP
        >>> expert.reset(env); action = expert.act(env)  # doctest: +SKIP
    """

    def __init__(self, **client_kwargs: Any) -> None:
        super().__init__()
        self.client = ChatCompletionsClient(**client_kwargs)

    def respond(
        self,
        observation: dict[str, Any],
        instruction: str,
        history: Sequence[MemoryEntry],
        action_names: Sequence[str],
    ) -> str:
        messages, images = action_messages(observation, instruction, history, action_names)
        return self.client.complete(openai_messages(messages, images))
