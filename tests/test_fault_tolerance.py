"""SIGKILL a training subprocess at random points of every stage, resume it, and check nothing was lost and that
the resumed run is the uninterrupted one: the same heads, byte for byte, and the same results."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest

from collectors.expert import ExpertBuffer

ROOT = Path(__file__).resolve().parents[1]
EPISODES = 12  # per subset
# Long enough stages that a kill lands inside each of them, short enough for CI.
OVERRIDES = [f"expert.episodes_per_subset={EPISODES}", "checkpoint.expert_chunk=3", "offline.steps=600",
             "checkpoint.offline_every=50", "online.iterations=8", "checkpoint.online_every=1",
             "eval.methods=[none,complete,head_paper,head_rl,random_rl]", "expert.labels=[paper]", "online.init=head_paper",
             "logger.backend="]  # fmt: skip


def _command(out: Path) -> list[str]:
    return [sys.executable, "-m", "memctrl.train", "--config-name", "toy", f"output_dir={out}", *OVERRIDES]


def _running(out: Path) -> str | None:
    try:
        return json.loads((out / "state.json").read_text())["running"]
    except (FileNotFoundError, json.JSONDecodeError, KeyError):
        return None


@pytest.mark.slow
def test_sigkill_in_every_stage_then_resume_completes_and_loses_nothing(tmp_path):
    rng = random.Random(0)
    out = tmp_path / "run"
    killed_in = []
    for stage in ("expert", "offline", "online", "eval"):
        proc = subprocess.Popen(_command(out), cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        deadline = time.monotonic() + 240
        while _running(out) != stage and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        # A stage of this run lasts about 0.7 s on a fast 2-core machine (eval 1.8 s): kill well inside it, after
        # its first checkpoint (every few episodes or steps), on slower machines too.
        time.sleep(rng.uniform(0.05, 0.4))
        if proc.poll() is None:
            killed_in.append(_running(out))
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert len(killed_in) >= 3, f"kills landed in {killed_in}"
    final = subprocess.run(_command(out), cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert final.returncode == 0, final.stderr[-3000:]

    results = json.loads((out / "results.json").read_text())
    assert set(results["methods"]) == {"none", "complete", "head_paper", "head_rl", "random_rl"}
    whole = tmp_path / "uninterrupted"
    uninterrupted = subprocess.run(_command(whole), cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert uninterrupted.returncode == 0, uninterrupted.stderr[-3000:]
    for head in ("head_paper", "head_rl"):
        weights = Path("heads") / head / "model.safetensors"
        assert (out / weights).read_bytes() == (whole / weights).read_bytes(), f"{head} differs after the kills"
    assert results["methods"] == json.loads((whole / "results.json").read_text())["methods"]
    # Every expert episode collected is in the buffer exactly once, each with its steps 0..n-1 once.
    rows = [json.loads(line) for line in (out / "expert" / "texts.jsonl").read_text().splitlines()]
    buffer = ExpertBuffer.load(out / "expert")
    assert len(buffer) == len(rows)
    episode_ids = buffer.storage[: len(buffer)]["episode_id"].reshape(-1).tolist()
    assert sorted(set(episode_ids)) == list(range(5 * EPISODES))
    steps = Counter((r["episode_id"], r["step"]) for r in rows)
    assert max(steps.values()) == 1
    for episode in range(5 * EPISODES):
        n = sum(1 for r in rows if r["episode_id"] == episode)
        assert all(steps[(episode, t)] == 1 for t in range(n))
