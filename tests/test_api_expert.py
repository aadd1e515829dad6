"""The experts: ``openai`` through the ``openai`` client against a fake chat-completions server on 127.0.0.1,
``hf`` with a fake backbone."""

from __future__ import annotations

import base64
import io
import json
import logging
import re
import socket
import sys
import threading
from collections import deque
from email.message import Message
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from memctrl.envs import embodiedbench
from memctrl.envs.babyai import OracleExpert
from memctrl.experts import (
    APIRequestError,
    HFExpert,
    OpenAIExpert,
    RequestBudgetExceeded,
    api,
)
from memctrl.memory import MemoryEntry
from tests import fake_embodiedbench

KEY = "sk-test-4f9c2e7d1b-SECRET"
ACTIONS = ["find a Apple", "pick up the Apple", "find a Fridge", "open the Fridge"]
OK = {"env_feedback": "Last action executed successfully.", "last_action_success": 1.0}
FAILED = {
    "env_feedback": "Last action is invalid. Robot is not holding anything.",
    "last_action_success": 0.0,
}


def plan(*names: str) -> str:
    return json.dumps({
        "visual_state_description": "A kitchen.", "reasoning_and_reflection": "Get the apple first.",
        "language_plan": "; ".join(names),
        "executable_plan": [{"action_id": ACTIONS.index(n) if n in ACTIONS else 0, "action_name": n} for n in names],
    })  # fmt: skip


class ChatServer:
    """``POST /v1/chat/completions`` on 127.0.0.1, an OS-chosen port; answers ``script`` in order.

    Each scripted answer is ``(status, content, delay, headers)``: a 200 with a string content is a chat completion
    of that text, a 200 with bytes is sent as the body as it is, with anything else as a JSON body; another status is
    an OpenAI-style error.
    """

    def __init__(self) -> None:
        self.script: deque[tuple[int, object, float, dict[str, str]]] = deque()
        self.requests: list[tuple[Message, dict]] = []  # (headers, body) of every request received
        server = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                server.requests.append((self.headers, body))
                status, content, delay, headers = (
                    server.script.popleft() if server.script else (500, "script ran out", 0.0, {})
                )
                if self.path != "/v1/chat/completions":
                    status, content = 404, f"no route {self.path}"
                threading.Event().wait(delay)
                if status == 200 and isinstance(content, str):
                    payload = {
                        "id": "c1",
                        "object": "chat.completion",
                        "created": 0,
                        "model": body["model"],
                        "choices": [
                            {
                                "index": 0,
                                "message": {"role": "assistant", "content": content},
                                "finish_reason": "stop",
                            }
                        ],
                    }
                elif status == 200:
                    payload = content  # a raw body
                else:
                    payload = {"error": {"message": content, "type": "error"}}
                data = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
                try:
                    self.send_response(status)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(data)))
                    for name, value in headers.items():
                        self.send_header(name, value)
                    self.end_headers()
                    self.wfile.write(data)
                except (BrokenPipeError, ConnectionResetError):  # the client timed out and hung up
                    pass

            def log_message(self, *args) -> None:
                pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.base_url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.01}, daemon=True).start()

    def answer(
        self, content: object, status: int = 200, delay: float = 0.0, headers: dict[str, str] | None = None
    ) -> ChatServer:
        self.script.append((status, content, delay, headers or {}))
        return self


class StubEnv:
    language_skill_set = ACTIONS
    episode_language_instruction = "Put an apple in the fridge."

    def __init__(self, step: int = 0) -> None:
        self.last_observation = {
            "head_rgb": np.full((8, 6, 3), 40 + step, np.uint8),
            "description": "",
            "env_step": step,
        }


@pytest.fixture
def server():
    pytest.importorskip("openai")  # CI installs it with .[dev]
    chat = ChatServer()
    yield chat
    chat.httpd.shutdown()
    chat.httpd.server_close()


@pytest.fixture
def expert_factory(server, tmp_path, monkeypatch):
    monkeypatch.setenv("MEMCTRL_TEST_KEY", KEY)

    def build(**kwargs) -> OpenAIExpert:
        options = dict(base_url=server.base_url, model="gpt-4o-test", cache_dir=tmp_path / "cache",
                       api_key_env="MEMCTRL_TEST_KEY", timeout_s=5.0, max_retries=2)  # fmt: skip
        return OpenAIExpert(**{**options, **kwargs})

    return build


def test_success_sends_embodiedbench_request_and_follows_the_plan_open_loop(server, expert_factory):
    server.answer(plan("find a Apple", "pick up the Apple", "find a Fridge"))
    expert = expert_factory()
    env = StubEnv()
    expert.reset(env)
    assert expert.act(env) == "find a Apple"
    headers, body = server.requests[0]
    assert headers["Authorization"] == f"Bearer {KEY}"
    assert body["model"] == "gpt-4o-test" and body["temperature"] == 0.0 and body["max_tokens"] == 2048
    assert body["response_format"]["type"] == "json_schema"
    assert body["response_format"]["json_schema"]["name"] == "embodied_planning"
    assert "executable_plan" in body["response_format"]["json_schema"]["schema"]["required"]
    content = body["messages"][0]["content"]
    images = [part["image_url"]["url"] for part in content if part["type"] == "image_url"]
    assert len(images) == 1 and images[0].startswith("data:image/png;base64,")
    png = Image.open(io.BytesIO(base64.b64decode(images[0].split(",", 1)[1])))
    assert np.array_equal(np.asarray(png), env.last_observation["head_rgb"])
    text = " ".join(part["text"] for part in content if part["type"] == "text")
    assert "action id 1: pick up the Apple" in text and "Put an apple in the fridge" in text
    # The rest of the plan runs open-loop, without a request; a failed action makes the expert replan.
    expert.update(OK)
    env = StubEnv(1)
    assert expert.act(env) == "pick up the Apple" and len(server.requests) == 1
    expert.update(FAILED)
    server.answer(plan("find a Apple"))
    assert expert.act(StubEnv(2)) == "find a Apple" and len(server.requests) == 2
    replan_text = " ".join(p.get("text", "") for p in server.requests[1][1]["messages"][0]["content"])
    assert (
        "pick up the Apple, env feedback: Last action is invalid. Robot is not holding anything."
        in replan_text
    )
    assert (expert.planner_calls, expert.plan_errors, expert.client.requests_made) == (2, 0, 2)


def test_malformed_answers_are_invalid_actions_and_the_replan_is_a_new_prompt(server, expert_factory):
    server.answer('{"executable_plan": [{"action_id": 0, "action_name": "find a Apple"')  # truncated JSON
    server.answer(plan("find a Fridge"))
    expert = expert_factory()
    expert.reset(StubEnv())
    assert expert.act(StubEnv()) == "" and expert.plan_errors == 1
    expert.update(
        {"env_feedback": "Last action is invalid. The plan held no action.", "last_action_success": 0.0}
    )
    assert expert.act(StubEnv()) == "find a Fridge" and len(server.requests) == 2  # not the cached bad answer
    # No known action name, empty text, null content (a refusal): each an invalid action, never a crash.
    null_content = {"id": "c2", "object": "chat.completion", "created": 0, "model": "gpt-4o-test",
                    "choices": [{"index": 0, "message": {"role": "assistant", "content": None},
                                 "finish_reason": "stop"}]}  # fmt: skip
    for step, answer in enumerate([plan("fly to the moon"), "", null_content], start=5):
        server.answer(answer)
        expert.reset(StubEnv())
        assert expert.act(StubEnv(step)) == ""
    assert (expert.plan_errors, len(server.requests)) == (4, 5)


def test_429_with_retry_after_and_5xx_are_retried_by_the_client(server, expert_factory, caplog):
    server.answer("rate limited", status=429, headers={"Retry-After": "0"}).answer("busy", status=503)
    server.answer(plan("find a Fridge"))
    expert = expert_factory(max_retries=2)
    expert.reset(StubEnv())
    with caplog.at_level(logging.WARNING, logger="memctrl.experts.api"):
        assert expert.act(StubEnv()) == "find a Fridge"
    assert expert.client.requests_made == 3 and len(server.requests) == 3
    assert "HTTP 429" in caplog.text and "HTTP 503" in caplog.text and KEY not in caplog.text
    server.answer("rate limited", status=429, headers={"Retry-After": "0"})
    server.answer("rate limited", status=429, headers={"Retry-After": "0"})
    with pytest.raises(
        APIRequestError, match=r"failed after 2 requests: .*still rate limited after every retry"
    ):
        expert_factory(max_retries=1).act(StubEnv(1))


def test_a_timed_out_request_is_retried_and_persistent_timeouts_raise(server, expert_factory):
    server.answer(plan("find a Apple"), delay=1.0).answer(plan("find a Fridge"))
    expert = expert_factory(timeout_s=0.3)
    expert.reset(StubEnv())
    assert expert.act(StubEnv()) == "find a Fridge" and expert.client.requests_made == 2
    server.answer(plan("find a Apple"), delay=1.0).answer(plan("find a Apple"), delay=1.0)
    expert = expert_factory(timeout_s=0.3, max_retries=1)
    expert.reset(StubEnv())
    with pytest.raises(APIRequestError, match=r"no answer within timeout_s=0\.3 in 2 requests"):
        expert.act(StubEnv(3))


def test_an_unreachable_server_names_the_url_and_what_to_check(server, tmp_path):
    with socket.socket() as probe:  # a port on 127.0.0.1 that nothing listens on once closed
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    expert = OpenAIExpert(base_url=f"http://127.0.0.1:{port}/v1", model="m", cache_dir=tmp_path, api_key_env="",
                          max_retries=0, timeout_s=2.0)  # fmt: skip
    expert.reset(StubEnv())
    with pytest.raises(APIRequestError, match=rf"127\.0\.0\.1:{port}/v1/chat/completions \(model 'm'\): could not "
                       r"connect in 1 request .*check that the server is running"):  # fmt: skip
        expert.act(StubEnv())


def test_request_budget_counts_retries_and_raises_when_used_up(server, expert_factory):
    server.answer("rate limited", status=429, headers={"Retry-After": "0"})
    server.answer("rate limited", status=429, headers={"Retry-After": "0"}).answer(plan("find a Apple"))
    expert = expert_factory(max_requests=2, max_retries=5)
    expert.reset(StubEnv())
    with pytest.raises(RequestBudgetExceeded, match=r"budget of 2 HTTP requests .*; last: .*429"):
        expert.act(StubEnv())
    assert len(server.requests) == 2 and expert.client.requests_made == 2
    with pytest.raises(RequestBudgetExceeded, match="budget of 2 HTTP requests"):
        expert.act(StubEnv())
    assert len(server.requests) == 2  # a used-up budget sends nothing


def test_a_cached_answer_costs_no_request(server, expert_factory):
    server.answer(plan("find a Apple", "pick up the Apple"))
    first = expert_factory()
    first.reset(StubEnv())
    assert first.act(StubEnv()) == "find a Apple"
    rerun = expert_factory(max_requests=0)  # any request would raise RequestBudgetExceeded
    rerun.reset(StubEnv())
    assert rerun.act(StubEnv()) == "find a Apple"
    assert (rerun.client.requests_made, rerun.client.cache_hits, len(server.requests)) == (0, 1, 1)
    other_model = expert_factory(model="another-model", max_requests=0)  # the model is part of the key
    other_model.reset(StubEnv())
    with pytest.raises(RequestBudgetExceeded):
        other_model.act(StubEnv())


def test_errors_that_cannot_be_retried_raise_at_once_and_never_show_the_key(server, expert_factory):
    server.answer(f"Incorrect API key provided: {KEY}.", status=401)
    expert = expert_factory()
    expert.reset(StubEnv())
    with pytest.raises(APIRequestError, match=r"/v1/chat/completions \(model 'gpt-4o-test'\) failed after 1 "
                       r"request: .*401.*\[redacted\].*check the API key in \$MEMCTRL_TEST_KEY") as error:  # fmt: skip
        expert.act(StubEnv())
    assert KEY not in str(error.value) and len(server.requests) == 1
    assert error.value.__cause__ is None and error.value.__suppress_context__  # no client traceback chained


def test_bodies_that_are_not_chat_completions_are_retried_then_named_in_one_line(
    server, expert_factory, monkeypatch, caplog
):
    monkeypatch.setattr(api, "MALFORMED_RETRY_DELAY_S", 0.0)
    server.answer(b'{"id": "c1", "choices": [{"message": {"content": "find a')  # truncated JSON
    server.answer({"object": "chat.completion", "choices": []}).answer(plan("find a Fridge"))
    expert = expert_factory(max_retries=2)
    expert.reset(StubEnv())
    with caplog.at_level(logging.WARNING, logger="memctrl.experts.api"):
        assert expert.act(StubEnv()) == "find a Fridge"
    assert expert.client.requests_made == 3 and len(server.requests) == 3
    assert "HTTP 200 with a body that is not JSON" in caplog.text
    assert "HTTP 200 with JSON without choices[0].message" in caplog.text
    # Malformed in every try: one line naming the endpoint and what came back; nothing is cached.
    server.answer(b"<html>502 Bad Gateway</html>").answer({"not": "chat completions"})
    expert = expert_factory(max_retries=1, cache_dir=expert.client.cache_dir / "second")
    expert.reset(StubEnv())
    with pytest.raises(APIRequestError) as error:
        expert.act(StubEnv(1))
    message = str(error.value)
    assert "\n" not in message and error.value.__cause__ is None
    assert re.search(
        r"/v1/chat/completions \(model 'gpt-4o-test'\) did not answer in the chat-completions format in 2 "
        r"requests, the last HTTP 200 with JSON without choices\[0\]\.message: \{\"not\": \"chat completions\"\}; "
        r"check that base_url is the API root",
        message,
    )
    assert not (expert.client.cache_dir / "second").exists()
    # The budget caps these retries too, and says what the last answer was.
    server.answer(b"not json")
    expert = expert_factory(max_retries=3, max_requests=1, cache_dir=expert.client.cache_dir / "third")
    expert.reset(StubEnv())
    with pytest.raises(RequestBudgetExceeded, match=r"budget of 1 HTTP requests .*; last: .*HTTP 200 with a body "
                       r"that is not JSON"):  # fmt: skip
        expert.act(StubEnv(2))
    assert len(server.requests) == 6


def test_an_answer_over_max_response_bytes_is_refused_and_not_cached(server, expert_factory):
    server.answer("x" * 5000)
    expert = expert_factory(max_response_bytes=4000)
    expert.reset(StubEnv())
    with pytest.raises(APIRequestError, match=r"\(model 'gpt-4o-test'\) answered 5\d{3} bytes, over "
                       r"expert\.max_response_bytes=4000; raise expert\.max_response_bytes") as error:  # fmt: skip
        expert.act(StubEnv())
    assert "\n" not in str(error.value)
    assert len(server.requests) == 1 and not expert.client.cache_dir.exists()  # not retried, not cached
    server.answer(plan("find a Apple"))
    assert expert.act(StubEnv()) == "find a Apple" and len(list(expert.client.cache_dir.iterdir())) == 1
    with pytest.raises(ValueError, match=r"expert\.max_response_bytes >= 1, got .* and 0"):
        expert_factory(max_response_bytes=0)


@pytest.mark.parametrize("damage", ['{"model": "gpt-4o-test", "cont', '{"model": "gpt-4o-test"}', "[1, 2]"])
def test_a_corrupt_cache_entry_is_named_skipped_and_rewritten(server, expert_factory, caplog, damage):
    server.answer(plan("find a Apple"))
    first = expert_factory()
    first.reset(StubEnv())
    assert first.act(StubEnv()) == "find a Apple"
    (entry,) = first.client.cache_dir.iterdir()
    entry.write_text(damage)
    server.answer(plan("find a Fridge"))
    rerun = expert_factory()
    rerun.reset(StubEnv())
    with caplog.at_level(logging.WARNING, logger="memctrl.experts.api"):
        assert rerun.act(StubEnv()) == "find a Fridge"
    assert f"skipping the unreadable cached answer {entry}" in caplog.text
    assert (rerun.client.requests_made, rerun.client.cache_hits) == (1, 0)
    assert json.loads(entry.read_text()) == {"model": "gpt-4o-test", "content": plan("find a Fridge")}


def test_the_key_never_appears_in_any_file_under_the_output_dir(server, expert_factory, tmp_path, caplog):
    server.answer("rate limited", status=429, headers={"Retry-After": "0"}).answer(plan("find a Apple"))
    server.answer("not json")
    with caplog.at_level(logging.DEBUG):  # every logger: memctrl's, openai's and its HTTP client's
        expert = expert_factory()
        expert.reset(StubEnv())
        expert.act(StubEnv())
        expert.update(FAILED)
        expert.act(StubEnv(1))
    files = [p for p in tmp_path.rglob("*") if p.is_file()]
    assert len(files) == 2  # one cached answer per prompt
    assert all(KEY.encode() not in p.read_bytes() for p in files) and KEY not in caplog.text
    assert set(json.loads(files[0].read_text())) == {"model", "content"}


def test_the_key_comes_only_from_the_environment(server, tmp_path, monkeypatch):
    monkeypatch.delenv("MEMCTRL_MISSING_KEY", raising=False)
    with pytest.raises(ValueError, match="'MEMCTRL_MISSING_KEY' named by api_key_env is not set"):
        OpenAIExpert(
            base_url=server.base_url, model="m", cache_dir=tmp_path, api_key_env="MEMCTRL_MISSING_KEY"
        )
    monkeypatch.setenv("OPENAI_API_KEY", KEY)  # must not reach a server that was given no key
    server.answer(plan("find a Apple"))
    local = OpenAIExpert(base_url=server.base_url, model="m", cache_dir=tmp_path, api_key_env="")
    local.reset(StubEnv())
    assert local.act(StubEnv()) == "find a Apple"
    assert server.requests[0][0]["Authorization"] == "Bearer EMPTY"  # vLLM's placeholder


def test_a_missing_openai_package_says_what_to_install(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "openai", None)  # `import openai` raises ImportError
    with pytest.raises(
        ImportError, match=r"pip install 'memctrl\[openai\]' \(or pip install -e '\.\[openai\]'"
    ):
        OpenAIExpert(base_url="http://127.0.0.1:9/v1", model="m", cache_dir=tmp_path, api_key_env="")


def test_openai_expert_plays_an_embodiedbench_episode(server, expert_factory, monkeypatch, tmp_path):
    installed = fake_embodiedbench.install(monkeypatch, tmp_path / "eb")
    monkeypatch.setattr(embodiedbench, "X_TMP_DIR", str(installed.x_tmp_dir))
    env = embodiedbench.EBAlfredAdapter("base", resolution=16)
    env.reset(episode_index=2)
    server.answer(plan("find a Apple", "pick up the Apple"))
    expert = expert_factory()
    expert.reset(env)
    done, steps = False, 0
    while not done:
        _, _, done, info = env.step(expert.act(env))
        expert.update(info)
        steps += 1
    assert info["task_success"] == 1.0 and steps == 2 and len(server.requests) == 1


class PlanBackbone:
    """The ``Backbone`` protocol's ``act``: answers the scripted texts and records what it was shown."""

    embedding_dim = 4

    def __init__(self, *answers: str) -> None:
        self.answers = list(answers)
        self.calls: list[tuple] = []

    def act(self, observation, instruction, context, action_names):
        self.calls.append((observation, instruction, list(context), list(action_names)))
        return self.answers.pop(0)


def test_hf_expert_decodes_the_backbones_plan_and_prompts_with_the_whole_history():
    backbone = PlanBackbone(plan("find a Apple", "pick up the Apple"), plan("open the Fridge"), "{broken")
    expert = HFExpert(backbone)
    expert.reset(StubEnv())
    assert expert.act(StubEnv()) == "find a Apple"
    expert.update(OK)
    assert expert.act(StubEnv(1)) == "pick up the Apple" and len(backbone.calls) == 1
    expert.update(FAILED)
    assert expert.act(StubEnv(2)) == "open the Fridge"
    _, instruction, context, names = backbone.calls[1]
    assert instruction == "Put an apple in the fridge." and names == ACTIONS
    assert [(e.action, e.step, e.success) for e in context] == [
        ("find a Apple", 0, True),
        ("pick up the Apple", 1, False),
    ]
    assert all(isinstance(e, MemoryEntry) for e in context)
    expert.update(OK)
    assert expert.act(StubEnv(3)) == "" and expert.plan_errors == 1
    expert.update(OK)
    with pytest.raises(RuntimeError, match="without a preceding act"):
        expert.update(OK)


def test_make_expert_builds_each_kind_from_its_config_group(server, tmp_path, monkeypatch):
    from hydra import compose, initialize_config_dir

    import memctrl.factories
    from memctrl.factories import make_expert
    from memctrl.rundir import RunDir

    def composed(*overrides):
        with initialize_config_dir(config_dir=str(Path(__file__).resolve().parents[1] / "configs"), version_base="1.3"):
            return compose(config_name="default", overrides=[f"output_dir={tmp_path}", *overrides])

    monkeypatch.setenv("OPENAI_API_KEY", KEY)
    cfg = composed("expert=openai", f"expert.base_url={server.base_url}", "expert.max_requests=7", "expert.p_random=0.25",
                   "expert.max_response_bytes=5000")
    expert = make_expert(cfg, RunDir(tmp_path), seed=0)
    assert expert.expert.client.budget.path == tmp_path / "expert" / "requests.json"
    assert expert.expert.client.max_response_bytes == 5000
    assert isinstance(expert.expert, OpenAIExpert) and expert.p_random == 0.25
    assert expert.expert.client.max_requests == 7 and expert.expert.client.cache_dir == tmp_path / "expert" / "cache"
    monkeypatch.setattr(memctrl.factories, "make_backbone", lambda cfg: PlanBackbone(plan(cfg["model"])))
    hf = make_expert(composed("expert=hf", "expert.backbone.model=find a Fridge"), RunDir(tmp_path), seed=0).expert
    assert isinstance(hf, HFExpert) and hf.act(StubEnv()) == "find a Fridge"
    assert isinstance(make_expert(composed(), RunDir(tmp_path), seed=0).expert, OracleExpert)
