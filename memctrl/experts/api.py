"""``expert.kind: openai``: any OpenAI-compatible chat-completions endpoint as the expert (GPT-4o as in the paper,
or a local vLLM / lmdeploy server), spoken through the ``openai`` package (``pip install 'memctrl[openai]'``).

Each planner call is one user turn, the image sent as a PNG data URL, and EmbodiedBench's output schema as
``response_format``. On EB-ALFRED / EB-Habitat (``eb_prompt="eb_alfred"`` / ``"eb_habitat"``) the turn is
EmbodiedBench's own prompt, ``memctrl.backbones.eb_prompts.eb_action_messages``: its 10 in-context examples, rules
and guidelines, with the paper's Important Rules; the GPT-4o success rates the paper cites (56.3% EB-ALFRED, 59.0%
EB-Habitat) were measured with that prompt. EmbodiedBench adds its JSON description to the prompt only for models
served without a JSON schema, so it is added here only when ``response_format`` is ``None``. Elsewhere (BabyAI-EB)
the turn is ``memctrl.backbones.prompts.action_messages``. The response is decoded by action name
(``decode_plan``); a response that gives no executable action makes ``act`` return ``""``, which the env counts
as an invalid action.

What a run costs and what it leaves behind:

* **Key.** Read from the environment variable named by ``api_key_env`` and given only to the ``openai`` client;
  it is not stored in the cache, logged, or put in error messages (server error texts are redacted).
* **Cache.** Every answer is stored under ``cache_dir`` as ``<sha256>.json`` = ``{"model", "content"}``, keyed by
  the model, the messages and the generation settings, so a rerun of the same episodes sends no request.
* **Retries.** The ``openai`` client retries 429, 408, 409, 5xx, timeouts and dropped connections up to
  ``max_retries`` times with its own exponential backoff, or the server's ``Retry-After``; what still fails, and
  every other error, raises ``APIRequestError``. Each request has ``timeout_s``.
* **Budget.** At most ``max_requests`` HTTP requests per expert (retries included; cache hits are free); one more
  raises ``RequestBudgetExceeded``.
"""

from __future__ import annotations

import base64
import hashlib
import io
import json
import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
from PIL import Image

from memctrl.backbones.eb_prompts import EB_PROMPT_ENVS, eb_action_messages
from memctrl.backbones.prompts import action_messages
from memctrl.errors import ConfigError, MemCtrlError, MissingDependencyError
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


class RequestBudgetExceeded(MemCtrlError, RuntimeError):
    """The expert used up its ``max_requests`` HTTP requests."""


class APIRequestError(MemCtrlError, RuntimeError):
    """The endpoint refused a request, kept failing after every retry, or did not speak chat-completions."""


# What to check after an HTTP error the client did not, or no longer, retry; `{key}` is api_key_env.
STATUS_HINTS = {
    400: "the server refused the request: check that the model takes images and a json_schema response_format",
    401: "check the API key in ${key}",
    403: "check that the API key in ${key} may use this model",
    404: "check that base_url is the API root (e.g. https://api.openai.com/v1, http://localhost:8000/v1) and that "
    "the server serves the model",
    422: "the server refused the request: check that the model takes images and a json_schema response_format",
    429: "still rate limited after every retry: raise expert.max_retries or lower the request rate",
}
# Statuses the openai client retries besides 5xx (its `_should_retry`): failing on one after the budget cut the
# retries short is the budget's doing, not the server's.
RETRIED_STATUSES = (408, 409, 429)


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
    """``openai``'s ``chat.completions.create`` behind a disk cache and a request budget.

    Keyword Args:
        base_url: the API root, e.g. ``https://api.openai.com/v1`` or ``http://localhost:8000/v1``.
        model: the model name sent with each request.
        cache_dir: where answers are cached.
        api_key_env: the environment variable holding the key; ``""`` for a server without authentication
            (sends vLLM's placeholder key ``EMPTY``).
        max_requests: HTTP requests allowed (retries included).
        timeout_s: seconds per request.
        max_retries: retries of one request after a 429, a 5xx, a timeout or a dropped connection.
        retry_base_delay_s: accepted for existing configs and unused: the ``openai`` client backs off on its own
            (exponentially, or as the server's ``Retry-After`` says).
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
        try:
            import openai
        except ImportError as err:
            raise MissingDependencyError(
                "expert.kind=openai needs the openai package: pip install 'memctrl[openai]' "
                "(or pip install -e '.[openai]' from a checkout)"
            ) from err
        if api_key_env:
            if api_key_env not in os.environ:
                raise ConfigError(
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
        self.base_url = base_url.rstrip("/")
        self.model = model
        self.cache_dir = Path(cache_dir)
        self.api_key_env = api_key_env
        self.max_requests = max_requests
        self.timeout_s = timeout_s
        self.max_retries = max_retries
        self.generation = {"temperature": temperature, "max_tokens": max_tokens}
        if response_format is not None:
            self.generation["response_format"] = response_format
        self.requests_made = 0
        self.cache_hits = 0
        # The HTTP client's hooks see every request the openai client sends, its retries included.
        http_client = openai.DefaultHttpxClient(
            event_hooks={"request": [self._count_request], "response": [self._warn_on_retryable]}
        )
        self._openai = openai.OpenAI(
            base_url=self.base_url,
            api_key=self._api_key or "EMPTY",  # never None: openai would send $OPENAI_API_KEY to this server
            timeout=timeout_s,
            max_retries=max_retries,
            http_client=http_client,
        )

    def complete(self, messages: list[dict[str, Any]]) -> str:
        """The assistant's text for ``messages`` (``""`` when it sent none), from the cache or the endpoint."""
        body = {"model": self.model, "messages": messages, **self.generation}
        encoded = json.dumps(body, sort_keys=True).encode("utf-8")
        path = self.cache_dir / f"{hashlib.sha256(encoded).hexdigest()}.json"
        if path.is_file():
            self.cache_hits += 1
            return json.loads(path.read_text(encoding="utf-8"))["content"]
        content = self._create(body)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps({"model": self.model, "content": content}), encoding="utf-8")
        tmp.replace(path)  # atomic: an interrupted run never leaves a half-written answer behind
        return content

    def _create(self, body: dict[str, Any]) -> str:
        import openai  # present: the constructor imported it

        remaining = self.max_requests - self.requests_made
        if remaining <= 0:
            raise RequestBudgetExceeded(self._budget_message())
        # The budget caps this call's retries, so the client never sends a request past it.
        retries = min(self.max_retries, remaining - 1)
        sent_before = self.requests_made
        try:
            completion = self._openai.with_options(max_retries=retries).chat.completions.create(**body)
        except openai.APIError as err:
            # `from None` everywhere: the client's exception holds the request, and with it the key.
            message = self._error_message(err, self.requests_made - sent_before)
            if retries < self.max_retries and _retryable(err) and self.requests_made >= self.max_requests:
                raise RequestBudgetExceeded(f"{self._budget_message()}; last: {message}") from None
            raise APIRequestError(message) from None
        try:
            content = completion.choices[0].message.content
        except (AttributeError, IndexError, TypeError):
            raise APIRequestError(
                f"{self._where()} did not answer in the chat-completions format (choices[0].message.content): "
                f"{self._redact(str(completion))[:300]!r}"
            ) from None
        return content or ""  # null content (a refusal): no plan, an invalid action

    def _count_request(self, request: Any) -> None:
        self.requests_made += 1

    def _warn_on_retryable(self, response: Any) -> None:
        if response.status_code in RETRIED_STATUSES or response.status_code >= 500:
            logger.warning(
                "%s answered HTTP %d (request %d of max_requests=%d); the openai client retries each request up "
                "to max_retries=%d times",
                self._where(),
                response.status_code,
                self.requests_made,
                self.max_requests,
                self.max_retries,
            )

    def _where(self) -> str:
        return f"{self.base_url}/chat/completions (model {self.model!r})"

    def _budget_message(self) -> str:
        return (
            f"the expert's budget of {self.max_requests} HTTP requests to {self.base_url} is used up "
            f"({self.cache_hits} answers came from the cache); raise expert.max_requests, or rerun to reuse the "
            f"cache in {self.cache_dir}"
        )

    def _error_message(self, err: Exception, requests: int) -> str:
        import openai

        tries = f"{requests} request{'' if requests == 1 else 's'}"
        if isinstance(err, openai.APITimeoutError):
            return (
                f"{self._where()}: no answer within timeout_s={self.timeout_s} in {tries}; raise expert.timeout_s "
                f"or check the server's load"
            )
        if isinstance(err, openai.APIConnectionError):
            return (
                f"{self._where()}: could not connect in {tries} ({self._redact(repr(err.__cause__))}); check that "
                f"the server is running and that base_url is right"
            )
        if isinstance(err, openai.APIStatusError):
            answer = self._redact(err.message)[:500]
            return f"{self._where()} failed after {tries}: {answer}; {self._hint(err.status_code)}"
        answer = self._redact(str(err))[:300]
        return f"{self._where()} did not answer in the chat-completions format: {answer}"

    def _hint(self, status: int) -> str:
        if status in (401, 403) and not self.api_key_env:
            return "the server wants a key: set expert.api_key_env to the environment variable holding it"
        if status >= 500:
            return "the server kept failing after every retry: check its logs"
        return STATUS_HINTS.get(status, "see the server's answer").format(key=self.api_key_env)

    def _redact(self, text: str) -> str:
        return text.replace(self._api_key, "[redacted]") if self._api_key else text


def _retryable(err: Exception) -> bool:
    """Whether the openai client retries ``err``: a timeout, a dropped connection, a 408/409/429 or a 5xx."""
    import openai

    if isinstance(err, openai.APIStatusError):
        return err.status_code in RETRIED_STATUSES or err.status_code >= 500
    return isinstance(err, openai.APIConnectionError)


class OpenAIExpert(PlanningExpert):
    """An OpenAI-compatible chat-completions model as the expert; see the module docstring.

    Keyword Args:
        eb_prompt: ``"eb_alfred"`` or ``"eb_habitat"`` prompts with EmbodiedBench's own prompt for that simulator
            (its examples are picked by the subset of the observation, ``obs["eval_set"]``); ``None`` with
            MemCtrl's (``prompts.action_messages``).
        base_url, model, cache_dir, api_key_env, max_requests, timeout_s, max_retries, retry_base_delay_s,
        temperature, max_tokens, response_format: as for ``ChatCompletionsClient``.

    Examples:
        >>> expert = OpenAIExpert(base_url="https://api.openai.com/v1", model="gpt-4o-2024-08-06",
        ...                       cache_dir="outputs/expert/cache", eb_prompt="eb_alfred")  # doctest: +SKIP
        >>> expert.reset(env); action = expert.act(env)  # doctest: +SKIP
    """

    def __init__(
        self, *, eb_prompt: Literal["eb_alfred", "eb_habitat"] | None = None, **client_kwargs: Any
    ) -> None:
        if eb_prompt is not None and eb_prompt not in EB_PROMPT_ENVS:
            raise ValueError(f"eb_prompt={eb_prompt!r} is not one of {EB_PROMPT_ENVS} (or None)")
        super().__init__()
        self.eb_prompt = eb_prompt
        self.client = ChatCompletionsClient(**client_kwargs)

    def respond(
        self,
        observation: dict[str, Any],
        instruction: str,
        history: Sequence[MemoryEntry],
        action_names: Sequence[str],
    ) -> str:
        if self.eb_prompt is None:
            messages, images = action_messages(observation, instruction, history, action_names)
        else:
            messages, images = eb_action_messages(
                observation, instruction, history, action_names, env=self.eb_prompt,
                json_template="response_format" not in self.client.generation,
            )  # fmt: skip
        return self.client.complete(openai_messages(messages, images))
