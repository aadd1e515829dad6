"""What a run directory guarantees: one writer, stages that know their settings, named errors for bad files."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from memctrl.checkpoint import CheckpointError
from memctrl.evaluate import evaluate
from memctrl.rundir import RunLock, RunLockedError, StaleStageError
from memctrl.stages import stage_config
from memctrl.train import train

ROOT = Path(__file__).resolve().parents[1]
SMALL = ("eval.methods=[none,head_rl]", "online.init=head_paper", "expert.labels=[paper]")


def toy(out: Path, *overrides: str):
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        return compose(config_name="toy", overrides=[f"output_dir={out}", *SMALL, *overrides])


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    train(toy(out))
    return out


def test_a_changed_setting_of_a_finished_stage_stops_the_rerun_naming_the_key(finished):
    config_before = (finished / "config.yaml").read_text()
    state_before = (finished / "state.json").read_text()
    with pytest.raises(StaleStageError, match=r"'online' stage .*online\.lr: 0\.0001 -> 0\.5.*restart_stage=online"):
        train(toy(finished, "online.lr=0.5"))
    # Nothing was changed: config.yaml still describes the heads beside it.
    assert (finished / "config.yaml").read_text() == config_before
    assert (finished / "state.json").read_text() == state_before


def test_settings_that_no_stage_records_rerun_only_evaluation(finished):
    head = finished / "heads" / "head_rl" / "model.safetensors"
    before = head.stat().st_mtime_ns
    train(toy(finished, "eval.episodes=2", "progress=false"))  # eval settings: the eval stage reruns, keyed
    assert head.stat().st_mtime_ns == before


def test_restarting_a_stage_reruns_the_stages_that_read_it_and_says_so(tmp_path, caplog):
    train(toy(tmp_path))
    rl = (tmp_path / "heads" / "head_rl" / "model.safetensors").read_bytes()
    with caplog.at_level("WARNING", logger="memctrl.train"):
        train(toy(tmp_path, "restart_stage=offline", "offline.steps=40"))
    assert "rerunning the online stage: its inputs ['heads/head_paper'] changed" in caplog.text
    assert (tmp_path / "heads" / "head_rl" / "model.safetensors").read_bytes() != rl
    state = json.loads((tmp_path / "state.json").read_text())
    assert state["stages"]["offline"]["config"]["offline.steps"] == 40


def test_a_second_process_on_the_same_directory_refuses_to_start(finished):
    with RunLock(finished):
        cmd = [sys.executable, "-m", "memctrl.train", "--config-name", "toy", f"output_dir={finished}", *SMALL]
        proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert f"in use by another process (PID {os.getpid()}" in proc.stderr and "Traceback" not in proc.stderr
    with pytest.raises(RunLockedError), RunLock(finished), RunLock(finished):
        pass
    with RunLock(finished), pytest.raises(RunLockedError):  # the standalone evaluation writes the run too
        evaluate(toy(finished))


def test_a_lock_left_by_a_killed_process_does_not_block(tmp_path):
    holder = subprocess.Popen(
        [sys.executable, "-c", f"from pathlib import Path; from memctrl.rundir import RunLock; import time;"
         f" lock = RunLock(Path({str(tmp_path)!r})); print('held', flush=True); time.sleep(60)"],
        cwd=ROOT, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    assert holder.stdout.readline().strip() == "held"
    with pytest.raises(RunLockedError, match=f"PID {holder.pid}"):
        RunLock(tmp_path)
    os.kill(holder.pid, signal.SIGKILL)
    holder.wait()
    deadline = time.monotonic() + 10
    while True:  # the kernel drops the dead holder's lock
        try:
            RunLock(tmp_path).release()
            break
        except RunLockedError:
            assert time.monotonic() < deadline
            time.sleep(0.05)
    assert (tmp_path / "run.lock").exists()  # the file stays; only the lock on it matters


def test_a_truncated_head_file_names_the_file_and_the_stage_that_rebuilds_it(finished, tmp_path):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(finished, run)
    weights = run / "heads" / "head_rl" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:20])
    offline_head = run / "heads" / "head_paper" / "model.safetensors"
    with pytest.raises(CheckpointError, match=r"heads/head_rl/model\.safetensors, written by the finished 'online' "
                                              r"stage, has 20 bytes.*Nothing was changed.*restart_stage=online"):
        train(toy(run))
    assert offline_head.is_file() and weights.stat().st_size == 20  # refused before anything was deleted


def test_a_corrupt_expert_buffer_and_cached_result_name_their_file(finished, tmp_path):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(finished, run)
    (run / "eval" / "h8" / "none.json").write_text("{not json")
    with pytest.raises(CheckpointError, match=r"none\.json is corrupt.*restart_stage=eval"):
        train(toy(run))
    (run / "expert" / "buffer" / "meta.json").write_text("garbage")
    with pytest.raises(CheckpointError, match=r"expert/buffer/meta\.json, written by the finished 'expert' stage, "
                                              r"has \d+ bytes.*restart_stage=expert"):
        train(toy(run, "stage=offline", "restart_stage=offline"))


def test_each_stage_records_only_the_keys_it_depends_on():
    cfg = toy(Path("/tmp/unused"))
    assert "online.lr" in stage_config(cfg, "online") and "online.lr" not in stage_config(cfg, "offline")
    assert "env.num_envs" not in stage_config(cfg, "expert") and "env.num_envs" in stage_config(cfg, "online")
    assert "eval.episodes" not in {k for s in ("expert", "offline", "online") for k in stage_config(cfg, s)}


def test_a_big_file_is_hashed_once_and_again_when_it_changes(tmp_path, monkeypatch):
    """Weights at or above checkpoint.MEMO_MIN_BYTES are hashed once per process, remembered by path, size, mtime
    and inode; a rewritten file (a re-shipped agent) is hashed again."""
    import hashlib

    from memctrl import checkpoint

    monkeypatch.setattr(checkpoint, "MEMO_MIN_BYTES", 1)
    monkeypatch.setattr(checkpoint, "_memo", {})
    weights = tmp_path / "model.safetensors"
    weights.write_bytes(b"old weights")
    assert checkpoint.file_digest(weights) == hashlib.sha256(b"old weights").hexdigest()
    assert len(checkpoint._memo) == 1
    assert checkpoint.file_digest(weights) == hashlib.sha256(b"old weights").hexdigest()
    replacement = tmp_path / "new.safetensors"
    replacement.write_bytes(b"new weights")
    replacement.replace(weights)  # as ship() replaces an agent: a new file at the same path
    assert checkpoint.file_digest(weights) == hashlib.sha256(b"new weights").hexdigest()
