"""Nothing silently wrong: damaged, mixed or stale artifacts are refused before anything is deleted, a resumed
stage is checked like a finished one, re-evaluation leaves no stale file, and memctrl.evaluate trains nothing."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

import memctrl.pipeline
from memctrl.checkpoint import CheckpointError
from memctrl.evaluate import evaluate
from memctrl.rundir import RunDir, StaleStageError
from memctrl.stages import STAGES, Stage, register, unregister
from memctrl.train import train

ROOT = Path(__file__).resolve().parents[1]
SMALL = ("eval.methods=[none,complete,head_paper,head_hindsight,head_rl]", "eval.episodes=4", "logger.backend=",
         "progress=false")  # fmt: skip


def toy(out: Path, *overrides: str):
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        return compose(config_name="toy", overrides=[f"output_dir={out}", *SMALL, *overrides])


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    train(toy(out))
    return out


@pytest.fixture
def run(finished, tmp_path):
    """A private copy of the finished run."""
    shutil.copytree(finished, tmp_path / "run")
    return tmp_path / "run"


def files_under(directory: Path) -> dict[str, bytes]:
    return {p.relative_to(directory).as_posix(): p.read_bytes() for p in sorted(directory.rglob("*"))
            if p.is_file() and p.name != "run.lock"}  # fmt: skip


def test_every_finished_stage_records_the_size_and_hash_of_each_file_it_wrote(finished):
    state = json.loads((finished / "state.json").read_text())
    artifacts = state["stages"]["expert"]["artifacts"]
    memmap = "expert/buffer/embedding_hindsight.memmap"
    assert artifacts[memmap]["size"] == (finished / memmap).stat().st_size and len(artifacts[memmap]["sha256"]) == 64
    assert "heads/head_paper/model.safetensors" in state["stages"]["offline"]["artifacts"]
    assert "heads/head_rl/model.safetensors" in state["stages"]["online"]["artifacts"]
    assert state["started"] == {}  # every stage that started finished


@pytest.mark.parametrize(
    ("damage", "stage"),
    [
        ("truncate:expert/buffer/embedding_hindsight.memmap", "expert"),
        ("zero:expert/buffer/label_paper.memmap", "expert"),
        ("delete:expert/buffer/label_paper.memmap", "expert"),
        ("truncate:heads/head_hindsight/model.safetensors", "offline"),
    ],
)
def test_a_damaged_artifact_stops_the_run_naming_it_before_anything_is_deleted(run, damage, stage):
    how, relative = damage.split(":")
    path = run / relative
    if how == "truncate":
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    elif how == "zero":
        path.write_bytes(bytes(path.stat().st_size))
    else:
        path.unlink()
    before = files_under(run)
    with pytest.raises(CheckpointError, match=rf"{relative}, written by the finished '{stage}' stage.*Nothing was "
                                              rf"changed.*restart_stage={stage}"):  # fmt: skip
        train(toy(run))
    assert files_under(run) == before  # no head, checkpoint or result was deleted or rewritten
    with pytest.raises(CheckpointError, match=rf"{relative}, written by the finished '{stage}' stage"):
        evaluate(toy(run))  # memctrl.evaluate checks them too


def test_the_restart_stage_a_damaged_artifact_names_remakes_it(run):
    memmap = run / "expert" / "buffer" / "embedding_hindsight.memmap"
    memmap.write_bytes(memmap.read_bytes()[:100])
    train(toy(run, "restart_stage=expert"))
    state = json.loads((run / "state.json").read_text())
    assert memmap.stat().st_size == state["stages"]["expert"]["artifacts"][RunDir(run).relative(memmap)]["size"] > 100


def test_a_resumed_unfinished_stage_with_changed_settings_is_refused_naming_the_key(tmp_path, monkeypatch):
    real = memctrl.pipeline.train_offline_head

    def killed_after_the_first_head(cfg, backbone, run, logger, name, **kwargs):
        real(cfg, backbone, run, logger, name, **kwargs)
        raise KeyboardInterrupt  # as a kill between the two offline heads

    monkeypatch.setattr(memctrl.pipeline, "train_offline_head", killed_after_the_first_head)
    with pytest.raises(KeyboardInterrupt):
        train(toy(tmp_path))
    monkeypatch.setattr(memctrl.pipeline, "train_offline_head", real)
    state = json.loads((tmp_path / "state.json").read_text())
    assert "offline" not in state["stages"] and state["started"]["offline"]["offline.lr"] == 0.001
    with pytest.raises(StaleStageError, match=r"unfinished 'offline' stage .*offline\.lr: 0\.001 -> 0\.5.*"
                                              r"restart_stage=offline"):  # fmt: skip
        train(toy(tmp_path, "offline.lr=0.5"))
    with pytest.raises(StaleStageError, match=r"unfinished 'offline' stage .*offline\.lr"):
        train(toy(tmp_path, "offline.lr=0.5", "stage=offline"))
    train(toy(tmp_path, "offline.lr=0.5", "restart_stage=offline"))  # starts it afresh with the new settings
    state = json.loads((tmp_path / "state.json").read_text())
    assert state["stages"]["offline"]["config"]["offline.lr"] == 0.5 and state["started"] == {}


def test_an_expert_buffer_never_mixes_settings(tmp_path, monkeypatch):
    real = memctrl.pipeline.collect_expert_chunk
    calls = []

    def killed_after_two_chunks(*args, **kwargs):
        if len(calls) == 2:
            raise KeyboardInterrupt
        calls.append(args)
        real(*args, **kwargs)

    monkeypatch.setattr(memctrl.pipeline, "collect_expert_chunk", killed_after_two_chunks)
    with pytest.raises(KeyboardInterrupt):
        train(toy(tmp_path, "stage=expert", "checkpoint.expert_chunk=2"))
    monkeypatch.setattr(memctrl.pipeline, "collect_expert_chunk", real)
    chunks = sorted(p.name for p in RunDir(tmp_path).expert_chunks.iterdir())
    with pytest.raises(StaleStageError, match=r"unfinished 'expert' stage .*expert\.p_random: 0\.5 -> 0\.0"):
        train(toy(tmp_path, "stage=expert", "checkpoint.expert_chunk=2", "expert.p_random=0.0"))
    assert sorted(p.name for p in RunDir(tmp_path).expert_chunks.iterdir()) == chunks  # kept, not mixed


def test_restart_stage_is_validated_whole_before_anything_is_deleted(run):
    before = files_under(run)
    with pytest.raises(StaleStageError, match=r"finished 'online' stage .*memory\.horizon: 8 -> 4.*"
                                              r"restart_stage=\[expert,online\]"):  # fmt: skip
        train(toy(run, "restart_stage=expert", "memory.horizon=4"))
    assert files_under(run) == before  # the expert files were not deleted
    train(toy(run, "restart_stage=[expert,online]", "memory.horizon=4"))  # both named: both redone
    state = json.loads((run / "state.json").read_text())
    assert state["stages"]["expert"]["config"]["memory.horizon"] == 4
    assert state["stages"]["online"]["config"]["memory.horizon"] == 4


def test_reevaluating_a_method_replaces_its_result_directory_whole(run):
    def method_dir(method):  # eval/h8/running/babyai_eb/planner_<method>
        return RunDir(run).eb_results("h8", "babyai_eb", "planner", method)

    assert {p.name for p in (method_dir("none") / "base" / "results").iterdir()} >= {"episode_3_final_res.json"}
    train(toy(run, "eval.episodes=2"))
    results = json.loads((run / "results.json").read_text())
    for method in results["methods"]:
        for subset in ("base", "long_horizon"):
            episodes = sorted(p.name for p in (method_dir(method) / subset / "results").glob("episode_*"))
            assert episodes == ["episode_1_final_res.json", "episode_2_final_res.json"]
            summary = json.loads((method_dir(method) / subset / "memctrl_summary.json").read_text())
            assert summary["num_episodes"] == 2
    assert not list(method_dir("none").parent.glob(".*.partial"))


def test_memctrl_evaluate_refuses_training_overrides_and_records_what_trained_the_heads(run):
    with pytest.raises(StaleStageError, match=r"memctrl\.evaluate trains nothing.*'offline' stage.*offline\.lr: "
                                              r"0\.001 -> 0\.01.*Nothing was changed.*settings it trained with "
                                              r"\(offline\.lr=0\.001\)"):  # fmt: skip
        evaluate(toy(run, "offline.lr=0.01"))
    assert not (run / "evaluate").exists()
    evaluate(toy(run, "memory.horizon=4"))  # what is measured may change
    results = json.loads((run / "evaluate" / "results.json").read_text())
    assert results["trained_with"]["offline"]["offline.lr"] == 0.001
    assert results["trained_with"]["online"]["online.lr"] == 0.0001
    provenance = results["provenance"]
    assert set(provenance["versions"]) >= {"torch", "torchrl", "tensordict", "transformers"}
    assert provenance["cpu_capability"] and provenance["torch_threads"] >= 1 and provenance["seed"] == 0


def test_a_new_stage_is_one_table_entry(tmp_path):
    def count_steps(cfg, backbone, run, logger):
        data = json.loads((run / "expert" / "stats.json").read_text())
        (run / "step_count.json").write_text(json.dumps({"samples": data["samples"]}))

    register(Stage("count", count_steps, keys=lambda cfg: ("expert",), files=lambda cfg, run: [run / "step_count.json"],
                   inputs=lambda cfg, run: {"expert/stats.json": run.expert / "stats.json"}),
             before="eval")  # fmt: skip
    try:
        assert list(STAGES).index("count") == list(STAGES).index("eval") - 1
        train(toy(tmp_path, "eval.methods=[none]"))
        state = json.loads((tmp_path / "state.json").read_text())
        assert "step_count.json" in state["stages"]["count"]["artifacts"]
        (tmp_path / "step_count.json").write_text("{}")
        with pytest.raises(CheckpointError, match=r"step_count\.json, written by the finished 'count' stage"):
            train(toy(tmp_path, "eval.methods=[none]"))
        train(toy(tmp_path, "eval.methods=[none]", "restart_stage=count"))
        assert json.loads((tmp_path / "step_count.json").read_text())["samples"] > 0
    finally:
        unregister("count")


def test_a_resumed_online_stage_makes_the_head_an_uninterrupted_run_makes(finished, tmp_path, monkeypatch):
    online = ("online.iterations=6", "checkpoint.online_every=2", "eval.methods=[none,head_rl]")
    whole, resumed = tmp_path / "whole", tmp_path / "resumed"
    for out in (whole, resumed):
        shutil.copytree(finished, out)
    train(toy(whole, *online, "restart_stage=online"))
    real = memctrl.pipeline._save

    def killed_after_iteration_2(path, head, optimizer, step, *args, **kwargs):
        real(path, head, optimizer, step, *args, **kwargs)
        if path.name == "head_rl.pt" and step == 2:
            raise KeyboardInterrupt  # as a kill right after the checkpoint

    monkeypatch.setattr(memctrl.pipeline, "_save", killed_after_iteration_2)
    with pytest.raises(KeyboardInterrupt):
        train(toy(resumed, *online, "restart_stage=online"))
    monkeypatch.setattr(memctrl.pipeline, "_save", real)
    train(toy(resumed, *online))  # resumes at iteration 2
    head = Path("heads/head_rl/model.safetensors")
    assert (resumed / head).read_bytes() == (whole / head).read_bytes()
    assert json.loads((resumed / "results.json").read_text())["methods"] == json.loads(
        (whole / "results.json").read_text()
    )["methods"]


def test_ctrl_c_prints_one_line_saying_the_run_resumes(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "run"
    command = [sys.executable, "-m", "memctrl.train", "--config-name", "toy", f"output_dir={out}", "logger.backend="]
    proc = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 240
    while not (out / "expert" / "chunks").is_dir() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 2, stderr[-2000:]
    assert "Traceback" not in stderr
    assert stderr.strip().splitlines()[-1] == (
        f"interrupted: every finished step is saved; rerun the same command to resume the run in {out}"
    )
    rerun = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    assert (out / "results.json").is_file()


def test_a_full_disk_prints_one_line_naming_the_file(tmp_path, monkeypatch, capsys):
    import errno

    import memctrl.checkpoint
    from memctrl.errors import run_cli

    def full(path, data):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(memctrl.checkpoint, "atomic_write_bytes", full)
    with pytest.raises(SystemExit) as exit_info:
        run_cli(train, toy(tmp_path))
    assert exit_info.value.code == 2
    line = capsys.readouterr().err.strip()
    assert "\n" not in line and line.startswith("error: no space left on the device while writing ")
    assert line.endswith(f"free some space, then rerun the same command to resume the run in {tmp_path}")


def test_an_expert_buffer_of_one_class_is_a_one_line_error(tmp_path, capsys):
    from memctrl.errors import run_cli

    with pytest.raises(SystemExit) as exit_info:  # one episode per subset: every paper label is positive
        run_cli(train, toy(tmp_path, "expert.episodes_per_subset=1", "expert.p_random=0.0"))
    assert exit_info.value.code == 2
    line = capsys.readouterr().err.strip()
    assert "\n" not in line and "both classes are needed: raise expert.p_random" in line
