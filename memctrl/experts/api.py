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
  the model, the messages and the generation settings, so a rerun of the same episodes sends no request. An entry
  that cannot be read is named in a warning and asked for again, then rewritten.
* **Retries.** The ``openai`` client retries 429, 408, 409, 5xx, timeouts and dropped connections up to
  ``max_retries`` times with its own exponential backoff, or the server's ``Retry-After``; a 200 whose body is not a
  chat completion (not JSON, or no ``choices[0].message``) is retried here within the same ``max_retries``. What
  still fails, and every other error, raises ``APIRequestError``. Each request has ``timeout_s``.
* **Size.** An answer body over ``max_response_bytes`` is refused with ``APIRequestError`` and not cached.
* **Budget.** At most ``max_requests`` HTTP requests (retries included; cache hits are free); one more raises
  ``RequestBudgetExceeded``. With ``budget_path`` (``make_expert`` gives ``<output_dir>/expert/requests.json``) the
  count is the whole run's: kept in that file under a lock, shared by the experts of every chunk and worker process,
  and continued by a resumed run. Without it, each expert object counts its own.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

from memctrl.backbones.eb_prompts import EB_PROMPT_ENVS, eb_action_messages
from memctrl.backbones.prompts import action_messages
from memctrl.errors import ConfigError, MemCtrlError, MissingDependencyError
from memctrl.experts.base import PlanningExpert
from memctrl.experts.budget import RequestBudget, RequestBudgetExceeded
from memctrl.experts.chat_format import RESPONSE_FORMAT, chat_content, openai_messages
from memctrl.memory import MemoryEntry

logger = logging.getLogger(__name__)


class APIRequestError(MemCtrlError, RuntimeError):
    """The endpoint refused a request, kept failing after every retry, did not speak chat-completions, or
    answered more than ``max_response_bytes``."""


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


# The first wait before retrying a 200 that was not a chat completion, doubled for each next retry up to 8 s: the
# openai client's own schedule (INITIAL_RETRY_DELAY, MAX_RETRY_DELAY) for the errors it retries.
MALFORMED_RETRY_DELAY_S = 0.5


class ChatCompletionsClient:
    """``openai``'s ``chat.completions.create`` behind a disk cache, a request budget and a response size cap.

    Keyword Args:
        base_url: the API root, e.g. ``https://api.openai.com/v1`` or ``http://localhost:8000/v1``.
        model: the model name sent with each request.
        cache_dir: where answers are cached.
        budget_path: the JSON file counting the run's requests (``RequestBudget``); ``None`` counts this
            object's alone.
        api_key_env: the environment variable holding the key; ``""`` for a server without authentication
            (sends vLLM's placeholder key ``EMPTY``).
        max_requests: HTTP requests allowed (retries included), per run with ``budget_path``.
        max_response_bytes: the largest answer body accepted, in bytes.
        timeout_s: seconds per request.
        max_retries: retries of one request after a 429, a 5xx, a timeout, a dropped connection or a body that is
            not a chat completion.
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
        budget_path: str | Path | None = None,
        api_key_env: str = "OPENAI_API_KEY",
        max_requests: int = 1000,
        max_response_bytes: int = 1_000_000,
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
        if max_requests < 0 or max_retries < 0 or max_response_bytes < 1:
            raise ConfigError(
                f"expert.max_requests and expert.max_retries must be >= 0 and expert.max_response_bytes >= 1, got "
                f"{max_requests}, {max_retries} and {max_response_bytes}"
            )
        self.base_url = base_url.rstrip("/")
        self.model = model
        self.cache_dir = Path(cache_dir)
        self.api_key_env = api_key_env
        self.budget = RequestBudget(max_requests, budget_path)
        self.max_response_bytes = max_response_bytes
        self.timeout_s = timeout_s
        self.max_retries = max_retries
        self.generation = {"temperature": temperature, "max_tokens": max_tokens}
        if response_format is not None:
            self.generation["response_format"] = response_format
        self.requests_made = 0  # by this object; the budget's count may be the whole run's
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

    @property
    def max_requests(self) -> int:
        return self.budget.max_requests

    def complete(self, messages: list[dict[str, Any]]) -> str:
        """The assistant's text for ``messages`` (``""`` when it sent none), from the cache or the endpoint."""
        body = {"model": self.model, "messages": messages, **self.generation}
        encoded = json.dumps(body, sort_keys=True).encode("utf-8")
        path = self.cache_dir / f"{hashlib.sha256(encoded).hexdigest()}.json"
        if path.is_file():
            try:
                content = json.loads(path.read_text(encoding="utf-8"))["content"]
                if not isinstance(content, str):
                    raise TypeError(f"content is {type(content).__name__}, not a string")
            except (OSError, ValueError, KeyError, TypeError) as err:  # a torn or edited file: one request
                logger.warning(
                    "skipping the unreadable cached answer %s (%s: %s; an entry is {\"model\", \"content\"}): "
                    "asking %s again and rewriting it",
                    path, type(err).__name__, err, self._where(),
                )  # fmt: skip
            else:
                self.cache_hits += 1
                return content
        content = self._create(body)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps({"model": self.model, "content": content}), encoding="utf-8")
        tmp.replace(path)  # atomic: an interrupted run never leaves a half-written answer behind
        return content

    def _create(self, body: dict[str, Any]) -> str:
        import openai  # present: the constructor imported it

        sent_before = self.requests_made
        malformed = ""  # what the last 200 answer was, if it was not a chat completion
        while True:
            sent = self.requests_made - sent_before
            remaining = self.max_requests - self.budget.used()
            if remaining <= 0:
                last = f"; last: {self._where()} answered HTTP 200 with {malformed}" if malformed else ""
                raise RequestBudgetExceeded(self._budget_message() + last)
            # The budget caps this call's retries, so the client never sends a request past it.
            retries = min(self.max_retries - sent, remaining - 1)
            create = self._openai.with_options(max_retries=retries).chat.completions.with_raw_response.create
            try:
                data = create(**body).http_response.content  # parsed here, so a malformed body can be retried
            except openai.APIError as err:
                if isinstance(err.__cause__, RequestBudgetExceeded):  # older openai wrap a hook's error
                    raise err.__cause__ from None
                # `from None` everywhere: the client's exception holds the request, and with it the key.
                message = self._error_message(err, self.requests_made - sent_before)
                if (
                    retries < self.max_retries - sent
                    and _retryable(err)
                    and self.budget.used() >= self.max_requests
                ):
                    raise RequestBudgetExceeded(f"{self._budget_message()}; last: {message}") from None
                raise APIRequestError(message) from None
            if len(data) > self.max_response_bytes:  # refused before it is parsed or cached
                raise APIRequestError(
                    f"{self._where()} answered {len(data)} bytes, over expert.max_response_bytes="
                    f"{self.max_response_bytes}; raise expert.max_response_bytes, or lower expert.max_tokens"
                )
            try:
                return chat_content(data)
            except ValueError as err:
                malformed = self._redact(str(err))
            sent = self.requests_made - sent_before
            if sent > self.max_retries:
                tries = f"{sent} request{'' if sent == 1 else 's'}"
                raise APIRequestError(
                    f"{self._where()} did not answer in the chat-completions format in {tries}, the last HTTP 200 "
                    f"with {malformed}; check that base_url is the API root of a chat-completions server (e.g. "
                    f"https://api.openai.com/v1, http://localhost:8000/v1)"
                )
            delay = min(MALFORMED_RETRY_DELAY_S * 2 ** (sent - 1), 8.0)  # the openai client's own backoff
            logger.warning(
                "%s answered HTTP 200 with %s; retrying in %.1f s (request %d of at most %d)",
                self._where(), malformed, delay, sent, self.max_retries + 1,
            )  # fmt: skip
            time.sleep(delay)

    def _count_request(self, request: Any) -> None:
        if not self.budget.take():  # another worker spent the run's last request
            raise RequestBudgetExceeded(self._budget_message())
        self.requests_made += 1

    def _warn_on_retryable(self, response: Any) -> None:
        if response.status_code in RETRIED_STATUSES or response.status_code >= 500:
            logger.warning(
                "%s answered HTTP %d (request %d of max_requests=%d); the openai client retries each request up "
                "to max_retries=%d times",
                self._where(),
                response.status_code,
                self.budget.used(),
                self.max_requests,
                self.max_retries,
            )

    def _where(self) -> str:
        return f"{self.base_url}/chat/completions (model {self.model!r})"

    def _budget_message(self) -> str:
        cache = f"{self.cache_hits} answers came from the cache"
        if self.budget.path is None:
            return (
                f"the expert's budget of {self.max_requests} HTTP requests to {self.base_url} is used up ({cache}); "
                f"raise expert.max_requests, or rerun to reuse the cache in {self.cache_dir}"
            )
        return (
            f"the run's budget of {self.max_requests} HTTP requests to {self.base_url} is used up: "
            f"{self.budget.used()} were sent in the whole run (every chunk, worker and resume), counted in "
            f"{self.budget.path} ({cache} here); raise expert.max_requests to continue the run"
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
        base_url, model, cache_dir, budget_path, api_key_env, max_requests, max_response_bytes, timeout_s,
        max_retries, retry_base_delay_s, temperature, max_tokens, response_format: as for
        ``ChatCompletionsClient``.

    Examples:
        >>> expert = OpenAIExpert(base_url="https://api.openai.com/v1", model="gpt-4o-2024-08-06",
        ...                       cache_dir="outputs/expert/cache", budget_path="outputs/expert/requests.json",
        ...                       eb_prompt="eb_alfred")  # doctest: +SKIP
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
