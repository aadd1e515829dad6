"""The API expert's request budget with a ``budget_path``: one count per run, shared by the experts of every chunk
and worker process, continued by a resumed run; against the fake chat-completions server of test_api_expert."""

from __future__ import annotations

import fcntl
import json
import multiprocessing
import os
import threading
from pathlib import Path

import pytest

from memctrl.errors import MemCtrlError
from memctrl.experts import OpenAIExpert, RequestBudgetExceeded
from tests.test_api_expert import StubEnv, plan, server  # noqa: F401  (server: the fake endpoint's fixture)


def chunk_expert(base_url: str, tmp_path: Path, max_requests: int) -> OpenAIExpert:
    """What make_expert builds for each chunk of episodes: a new object on the run's cache and count."""
    return OpenAIExpert(base_url=base_url, model="gpt-4o-test", cache_dir=tmp_path / "expert" / "cache",
                        budget_path=tmp_path / "expert" / "requests.json", api_key_env="", max_requests=max_requests,
                        max_retries=2, timeout_s=5.0)  # fmt: skip


def ask(expert: OpenAIExpert, step: int) -> str:
    """One planner call on a prompt of its own (the image differs per step), so never a cache hit of another."""
    expert.reset(StubEnv(step))
    return expert.act(StubEnv(step))


def test_every_chunk_and_a_resumed_run_spend_one_budget(server, tmp_path):  # noqa: F811
    count = tmp_path / "expert" / "requests.json"
    for _ in range(4):
        server.answer(plan("find a Apple"))
    server.answer("rate limited", status=429, headers={"Retry-After": "0"}).answer(plan("find a Apple"))
    first = chunk_expert(server.base_url, tmp_path, max_requests=5)
    assert [ask(first, 0), ask(first, 1)] == ["find a Apple"] * 2
    assert json.loads(count.read_text()) == {"requests_made": 2, "max_requests": 5}
    second = chunk_expert(server.base_url, tmp_path, max_requests=5)  # the next chunk: a new object
    assert ask(second, 2) == "find a Apple" and ask(second, 3) == "find a Apple"
    with pytest.raises(RequestBudgetExceeded) as error:  # a retry the run cannot pay for is not sent
        ask(second, 4)
    assert len(server.requests) == 5 and json.loads(count.read_text())["requests_made"] == 5
    message = str(error.value)
    assert "\n" not in message and message.startswith("the run's budget of 5 HTTP requests")
    assert f"5 were sent in the whole run (every chunk, worker and resume), counted in {count}" in message
    assert "raise expert.max_requests" in message and "last: " in message and "429" in message
    # A resumed run reads the count: a cached answer is still free, a new prompt needs a larger budget.
    resumed = chunk_expert(server.base_url, tmp_path, max_requests=5)
    assert ask(resumed, 0) == "find a Apple" and resumed.client.cache_hits == 1
    with pytest.raises(RequestBudgetExceeded, match="budget of 5 HTTP requests"):
        ask(resumed, 5)
    assert len(server.requests) == 5  # a used-up budget sends nothing
    raised = chunk_expert(server.base_url, tmp_path, max_requests=6)
    assert ask(raised, 4) == "find a Apple"  # the 429'd prompt, answered by the scripted plan
    assert json.loads(count.read_text()) == {"requests_made": 6, "max_requests": 6}
    # Without a budget_path each expert object counts its own, as before.
    server.answer(plan("find a Fridge")).answer(plan("find a Fridge"))
    for step in (10, 11):
        alone = OpenAIExpert(base_url=server.base_url, model="gpt-4o-test", cache_dir=tmp_path / "alone",
                             api_key_env="", max_requests=1)  # fmt: skip
        assert ask(alone, step) == "find a Fridge" and alone.client.budget.used() == 1


def spend_until_refused(base_url: str, tmp_path: Path, worker: int, results) -> None:
    """A worker process's expert stage: planner calls until the run's budget refuses one."""
    expert = chunk_expert(base_url, tmp_path, max_requests=12)
    answered = 0
    try:
        for step in range(50):  # at most 12 are answered
            ask(expert, 50 * worker + step)
            answered += 1
    except RequestBudgetExceeded as err:
        results.put((answered, expert.client.requests_made, str(err)))
    except Exception as err:  # reported, so the test fails at once rather than at its timeout
        results.put((answered, expert.client.requests_made, f"unexpected {err!r}"))


def test_worker_processes_share_the_runs_budget_under_its_lock(server, tmp_path):  # noqa: F811
    for _ in range(40):
        server.answer(plan("find a Apple"))
    chunk_expert(server.base_url, tmp_path, max_requests=12)  # creates expert/, as the stage does
    context = multiprocessing.get_context("fork")  # the children need only the server's URL, not its thread
    results = context.Queue()
    workers = [
        context.Process(target=spend_until_refused, args=(server.base_url, tmp_path, worker, results))
        for worker in range(3)
    ]
    for process in workers:
        process.start()
    outcomes = [results.get(timeout=120) for _ in workers]
    for process in workers:
        process.join(timeout=60)
        assert process.exitcode == 0
    assert sum(answered for answered, _, _ in outcomes) == 12 == sum(sent for _, sent, _ in outcomes)
    assert len(server.requests) == 12
    assert json.loads((tmp_path / "expert" / "requests.json").read_text()) == {
        "requests_made": 12,
        "max_requests": 12,
    }
    assert all("the run's budget of 12 HTTP requests" in message for _, _, message in outcomes)


def test_a_request_waits_while_another_process_holds_the_counts_lock(server, tmp_path):  # noqa: F811
    server.answer(plan("find a Apple"))
    expert = chunk_expert(server.base_url, tmp_path, max_requests=5)
    held = os.open(tmp_path / "expert" / "requests.json.lock", os.O_RDWR | os.O_CREAT)
    fcntl.flock(held, fcntl.LOCK_EX)  # as another worker does while it counts its request
    planner = threading.Thread(target=ask, args=(expert, 0))
    planner.start()
    planner.join(timeout=1.0)
    assert planner.is_alive() and server.requests == []  # nothing is sent before the count is updated
    os.close(held)
    planner.join(timeout=30)
    assert not planner.is_alive() and len(server.requests) == 1 and expert.client.budget.used() == 1


def test_a_damaged_count_is_refused_at_construction_naming_the_file(server, tmp_path):  # noqa: F811
    count = tmp_path / "expert" / "requests.json"
    count.parent.mkdir(parents=True)
    for damage in ('{"requests_made": 3', '{"requests_made": -1, "max_requests": 5}', '{"requests": 3}'):
        count.write_text(damage)
        with pytest.raises(MemCtrlError) as error:
            chunk_expert(server.base_url, tmp_path, max_requests=5)
        assert str(error.value).startswith(
            f"{count} does not hold the run's request count: it reads {damage!r}"
        )
        assert "restore it, or delete it to count from 0" in str(error.value)
    assert server.requests == []
