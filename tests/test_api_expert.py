"""The experts: ``openai`` against a real chat-completions HTTP server on 127.0.0.1, ``hf`` with a fake backbone."""

from __future__ import annotations

import base64
import io
import json
import logging
import threading
from collections import deque
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest
from omegaconf import OmegaConf
from PIL import Image

import memctrl.backbones
import memctrl.envs
from memctrl.envs import embodiedbench
from memctrl.experts import (
    APIRequestError,
    HFExpert,
    OpenAIExpert,
    RequestBudgetExceeded,
    make_expert,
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
    """A chat-completions endpoint on an OS-chosen port; answers ``script`` in order: ``(status, content, delay)``."""

    def __init__(self) -> None:
        self.script: deque[tuple[int, object, float]] = deque()
        self.requests: list[tuple[dict, dict]] = []  # (headers, body) of every request received
        server = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                server.requests.append((dict(self.headers), body))
                status, content, delay = (
                    server.script.popleft() if server.script else (500, "script ran out", 0.0)
                )
                threading.Event().wait(delay)
                if status == 200 and isinstance(content, str):
                    payload = {
                        "id": "c1",
                        "object": "chat.completion",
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
                data = json.dumps(payload).encode()
                try:
                    self.send_response(status)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(data)))
                    self.end_headers()
                    self.wfile.write(data)
                except (BrokenPipeError, ConnectionResetError):  # the client timed out and hung up
                    pass

            def log_message(self, *args) -> None:
                pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.base_url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.01}, daemon=True).start()

    def answer(self, content: object, status: int = 200, delay: float = 0.0) -> ChatServer:
        self.script.append((status, content, delay))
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
    chat = ChatServer()
    yield chat
    chat.httpd.shutdown()
    chat.httpd.server_close()


@pytest.fixture
def expert_factory(server, tmp_path, monkeypatch):
    monkeypatch.setenv("MEMCTRL_TEST_KEY", KEY)

    def build(**kwargs) -> OpenAIExpert:
        options = dict(base_url=server.base_url, model="gpt-4o-test", cache_dir=tmp_path / "cache",
                       api_key_env="MEMCTRL_TEST_KEY", retry_base_delay_s=0.01, timeout_s=5.0)  # fmt: skip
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


def test_malformed_json_is_an_invalid_action_and_the_replan_is_a_new_prompt(server, expert_factory):
    server.answer('{"executable_plan": [{"action_id": 0, "action_name": "find a Apple"')  # truncated JSON
    server.answer(plan("find a Fridge"))
    expert = expert_factory()
    expert.reset(StubEnv())
    assert expert.act(StubEnv()) == "" and expert.plan_errors == 1
    expert.update(
        {"env_feedback": "Last action is invalid. The plan held no action.", "last_action_success": 0.0}
    )
    assert expert.act(StubEnv()) == "find a Fridge" and len(server.requests) == 2  # not the cached bad answer
    server.answer(plan("fly to the moon"))  # no known action name: also invalid, never a crash
    expert.reset(StubEnv())
    assert expert.act(StubEnv(5)) == ""


def test_429_and_5xx_are_retried_with_backoff(server, expert_factory, caplog):
    server.answer("rate limited", status=429).answer("oops", status=500).answer("busy", status=503)
    server.answer(plan("find a Fridge"))
    expert = expert_factory(max_retries=3)
    expert.reset(StubEnv())
    with caplog.at_level(logging.WARNING, logger="memctrl.experts.api"):
        assert expert.act(StubEnv()) == "find a Fridge"
    assert expert.client.requests_made == 4 and len(server.requests) == 4
    assert "HTTP 429" in caplog.text and "retry 3/3" in caplog.text and KEY not in caplog.text


def test_a_timed_out_request_is_retried_and_persistent_timeouts_raise(server, expert_factory):
    server.answer(plan("find a Apple"), delay=1.0).answer(plan("find a Fridge"))
    expert = expert_factory(timeout_s=0.3)
    expert.reset(StubEnv())
    assert expert.act(StubEnv()) == "find a Fridge" and expert.client.requests_made == 2
    server.answer(plan("find a Apple"), delay=1.0).answer(plan("find a Apple"), delay=1.0)
    expert = expert_factory(timeout_s=0.3, max_retries=1)
    expert.reset(StubEnv())
    with pytest.raises(APIRequestError, match=r"failed 2 times; last error: no answer within timeout_s=0\.3"):
        expert.act(StubEnv(3))


def test_request_budget_counts_retries_and_raises_when_used_up(server, expert_factory):
    server.answer("rate limited", status=429).answer("rate limited", status=429).answer(plan("find a Apple"))
    expert = expert_factory(max_requests=2)
    expert.reset(StubEnv())
    with pytest.raises(RequestBudgetExceeded, match="budget of 2 HTTP requests"):
        expert.act(StubEnv())
    assert len(server.requests) == 2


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
    with pytest.raises(APIRequestError, match=r"HTTP 401.*\[redacted\]") as error:
        expert.act(StubEnv())
    assert KEY not in str(error.value) and len(server.requests) == 1
    server.answer({"not": "chat completions"})
    with pytest.raises(APIRequestError, match="chat-completions format"):
        expert.act(StubEnv(1))


def test_the_key_never_appears_in_any_file_under_the_output_dir(server, expert_factory, tmp_path, caplog):
    server.answer("rate limited", status=429).answer(plan("find a Apple")).answer("not json")
    with caplog.at_level(logging.DEBUG):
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
    server.answer(plan("find a Apple"))
    local = OpenAIExpert(
        base_url=server.base_url, model="m", cache_dir=tmp_path, api_key_env=""
    )  # a local server
    local.reset(StubEnv())
    assert local.act(StubEnv()) == "find a Apple" and "Authorization" not in server.requests[0][0]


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


def test_make_expert_selects_by_kind_and_validates(server, tmp_path, monkeypatch):
    monkeypatch.setenv("OPENAI_API_KEY", KEY)
    block = OmegaConf.create({"kind": "openai", "base_url": server.base_url, "model": "gpt-4o", "cache_dir": None,
                              "api_key_env": "OPENAI_API_KEY", "max_requests": 7, "timeout_s": 3, "p_random": 0.25})  # fmt: skip
    expert = make_expert(block, output_dir=tmp_path)
    assert isinstance(expert, OpenAIExpert) and expert.client.max_requests == 7
    assert expert.client.cache_dir == tmp_path / "expert" / "cache"
    with pytest.raises(ValueError, match="no output_dir"):
        make_expert(block)
    with pytest.raises(ValueError, match=r"needs \['expert.model'\]"):
        make_expert(OmegaConf.merge(block, {"model": None}), output_dir=tmp_path)
    with pytest.raises(ValueError, match=r"'gpt' is not one of \('oracle', 'openai', 'hf'\)"):
        make_expert({"kind": "gpt"})
    with pytest.raises(ValueError, match="needs an expert.backbone block"):
        make_expert({"kind": "hf"})
    monkeypatch.setattr(memctrl.backbones, "make_backbone", lambda cfg: PlanBackbone(plan(cfg["model"])))
    hf = make_expert({"kind": "hf", "backbone": {"kind": "hf", "model": "find a Fridge"}})
    assert isinstance(hf, HFExpert) and hf.act(StubEnv()) == "find a Fridge"
    assert isinstance(make_expert(OmegaConf.merge(block, {"kind": "oracle"})), memctrl.envs.OracleExpert)
