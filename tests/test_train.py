"""The toy recipe end to end: through ``train(cfg)``, as a subprocess, resumed, restarted and corrupted."""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from memctrl.checkpoint import CheckpointError
from memctrl.errors import ConfigError
from memctrl.evaluate import evaluate
from memctrl.heads import MemoryHead
from memctrl.train import train

ROOT = Path(__file__).resolve().parents[1]
METHODS = {"none", "complete", "simple", "head_paper", "head_rl", "random_paper", "random_rl", "novelty",
           "head_hindsight", "random_hindsight", "rule", "random1_paper", "random1_hindsight", "random1_rl"}  # fmt: skip
ONE_HEAD = ("expert.labels=[paper]", "online.init=head_paper")  # a run with head_paper as its only offline head


def toy(tmp_path: Path, *overrides: str):
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        return compose(config_name="toy", overrides=[f"output_dir={tmp_path}", *overrides])


@pytest.fixture(scope="module")
def toy_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("toy")
    return out, train(toy(out))


def test_toy_run_writes_every_method_in_the_results_schema(toy_run):
    out, results = toy_run
    on_disk = json.loads((out / "results.json").read_text())
    assert set(on_disk["methods"]) == METHODS == set(results["methods"])
    for m in on_disk["methods"].values():
        assert set(m["success"]) == {
            "base",
            "common_sense",
            "complex_instruction",
            "spatial",
            "long_horizon",
            "avg",
        }
        assert all(0.0 <= v <= 1.0 for v in m["success"].values())
        assert all(lo <= hi for lo, hi in m["success_ci95"].values())
        assert m["episodes"] == 5 * 4
    assert on_disk["methods"]["none"]["kept_fraction"] == 0.0
    assert on_disk["methods"]["complete"]["kept_fraction"] == 1.0
    assert on_disk["config"]["output_dir"] == str(out)
    assert "| head_rl |" in (out / "results.md").read_text()
    # Each head against each baseline on the same episodes, in results.json and results.md.
    assert set(on_disk["paired"]) == {"head_paper", "head_rl", "head_hindsight"}
    for head, comparisons in on_disk["paired"].items():
        assert set(comparisons) == {"none", "complete", "novelty", "rule", "random", "random1"}
        rival = "random_" + head.removeprefix("head_")
        expected = on_disk["methods"][head]["success"]["avg"] - on_disk["methods"][rival]["success"]["avg"]
        assert comparisons["random"]["diff"] == pytest.approx(expected)
        assert comparisons["random"]["episodes"] == 5 * 4
    assert "## Paired differences" in (out / "results.md").read_text()


def test_toy_run_leaves_heads_buffer_logs_and_state(toy_run):
    out, _ = toy_run
    for name in ("head_paper", "head_hindsight", "head_rl"):
        MemoryHead.from_pretrained(out / "heads" / name)
    assert (out / "expert" / "buffer" / "storage_metadata.json").is_file()
    # The memmap files hold the samples collected, not a fixed capacity (which would cost ~0.5 GB a run).
    samples = json.loads((out / "expert" / "stats.json").read_text())["samples"]
    meta = json.loads((out / "expert" / "buffer" / "meta.json").read_text())
    assert meta["embedding_paper"]["shape"] == [samples, 336]
    state = json.loads((out / "state.json").read_text())
    assert list(state["stages"]) == ["expert", "offline", "online", "eval"] and state["running"] is None
    assert state["stages"]["online"]["config"]["online.lr"] == 1e-4  # each stage records the keys it ran with
    assert set(state["stages"]["online"]["inputs"]) == {"heads/head_hindsight"}  # and the hashes of what it read
    scalars = out / "logs" / "memctrl" / "scalars"
    assert any(scalars.rglob("*head_paper_loss*"))


def test_rerun_on_a_finished_dir_redoes_nothing_but_eval(toy_run):
    out, _ = toy_run
    head = out / "heads" / "head_rl" / "model.safetensors"
    before = head.stat().st_mtime_ns
    again = train(toy(out))
    assert head.stat().st_mtime_ns == before
    assert again["methods"] == json.loads((out / "results.json").read_text())["methods"]


def test_a_cached_evaluation_is_reused_only_under_its_own_key(toy_run, tmp_path):
    out, results = toy_run
    run = tmp_path / "run"
    shutil.copytree(out, run)
    cached = run / "eval" / "h8" / "complete.json"
    entry = json.loads(cached.read_text())
    assert entry["summary"] == results["methods"]["complete"]
    # The same settings read the cache back; p_distract=0 changes the agent, so complete memory is played again.
    same = evaluate(toy(run, "eval.methods=[complete]"))
    assert same["methods"]["complete"] == results["methods"]["complete"]
    changed = evaluate(toy(run, "eval.methods=[complete]", "backbone.p_distract=0"))
    assert changed["methods"]["complete"]["success"]["avg"] != results["methods"]["complete"]["success"]["avg"]
    assert json.loads(cached.read_text())["key"] != entry["key"]
    # A head changed by hand is refused (its recorded hash); a retrained head is a new head file: its cached result
    # and its random control's are not reused.
    head = run / "heads" / "head_rl"
    MemoryHead(336, hidden_dim=32).save_pretrained(head)
    with pytest.raises(CheckpointError, match=r"heads/head_rl/model\.safetensors, written by the finished 'online'"):
        evaluate(toy(run, "eval.methods=[head_rl,random_rl]"))
    retrained = train(toy(run, "eval.methods=[head_rl,random_rl]", "restart_stage=online", "online.init=scratch"))
    assert retrained["methods"]["head_rl"]["kept_fraction"] != results["methods"]["head_rl"]["kept_fraction"]


def test_cached_result_from_before_keys_is_evaluated_again(toy_run, tmp_path):
    out, results = toy_run
    run = tmp_path / "run"
    shutil.copytree(out, run)
    cached = run / "eval" / "h8" / "none.json"
    cached.write_text(json.dumps({"success": {"avg": 0.99}}))  # an unkeyed summary, as older runs wrote
    again = evaluate(toy(run, "eval.methods=[none]"))
    assert again["methods"]["none"] == results["methods"]["none"]


def test_same_seed_same_results(toy_run, tmp_path):
    out, results = toy_run
    assert train(toy(tmp_path))["methods"] == results["methods"]


def test_stages_run_one_at_a_time_make_what_one_all_stages_run_makes(toy_run, tmp_path):
    """Each stage starts from its own seed: heads trained by separate ``stage=`` calls in one process (after other
    work drew random numbers) equal those of the all-stages run."""
    out, results = toy_run
    torch.rand(7)  # whatever ran before in this process
    for stage in ("expert", "offline", "online", "eval"):
        train(toy(tmp_path, f"stage={stage}"))
        torch.rand(3)
    for name in ("head_paper", "head_hindsight", "head_rl"):
        ours = MemoryHead.from_pretrained(tmp_path / "heads" / name).state_dict()
        theirs = MemoryHead.from_pretrained(out / "heads" / name).state_dict()
        assert all(torch.equal(ours[k], theirs[k]) for k in theirs), name
    assert json.loads((tmp_path / "results.json").read_text())["methods"] == results["methods"]


def test_corrupt_checkpoint_names_the_file_and_touches_nothing(tmp_path):
    train(toy(tmp_path, "stage=expert"))
    train(toy(tmp_path, "stage=offline", "checkpoint.offline_every=10"))
    ckpt = tmp_path / "checkpoints" / "head_paper.pt"
    ckpt.write_bytes(ckpt.read_bytes()[: len(ckpt.read_bytes()) // 2])  # truncate
    state = json.loads((tmp_path / "state.json").read_text())
    del state["stages"]["offline"]  # as if killed during the offline stage, after a checkpoint
    (tmp_path / "state.json").write_text(json.dumps(state))
    bookkeeping = {
        "config.yaml",
        "state.json",
    }  # the run's own notes: which config ran, which stage is running

    def contents():
        return {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file() and p.name not in bookkeeping}

    before = contents()
    with pytest.raises(
        CheckpointError, match=r"head_paper\.pt is corrupt or truncated.*restart_stage=offline"
    ):
        train(toy(tmp_path, "stage=offline"))
    assert contents() == before
    assert list(json.loads((tmp_path / "state.json").read_text())["stages"]) == ["expert"]
    train(toy(tmp_path, "stage=offline", "restart_stage=offline"))  # the offered way out works
    MemoryHead.from_pretrained(tmp_path / "heads" / "head_paper")


def test_non_finite_loss_stops_with_the_step_and_keeps_the_checkpoint(tmp_path, monkeypatch):
    train(toy(tmp_path, "stage=expert"))
    import losses.bce

    real = losses.bce.binary_cross_entropy_with_logits
    calls = {"n": 0}

    def poisoned(*args, **kwargs):
        calls["n"] += 1
        out = real(*args, **kwargs)
        return out * float("nan") if calls["n"] > 12 else out

    monkeypatch.setattr(losses.bce, "binary_cross_entropy_with_logits", poisoned)
    with pytest.raises(
        FloatingPointError, match=r"stage offline/head_paper at step 12; the last good checkpoint is"
    ):
        train(toy(tmp_path, "stage=offline", "checkpoint.offline_every=5"))
    state = torch.load(tmp_path / "checkpoints" / "head_paper.pt", weights_only=True)
    assert state["step"] == 10 and all(torch.isfinite(v).all() for v in state["head"].values())


def test_python_m_memctrl_train_runs_as_a_subprocess(tmp_path):
    cmd = [sys.executable, "-m", "memctrl.train", "--config-name", "toy", f"output_dir={tmp_path}",
           "eval.methods=[none,complete,head_paper]", *ONE_HEAD, "logger.backend="]  # fmt: skip
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert set(json.loads((tmp_path / "results.json").read_text())["methods"]) == {"none", "complete", "head_paper"}
    assert "Initialized LazyMemmapStorage" not in proc.stdout + proc.stderr  # torchrl's INFO lines are quiet


def test_hindsight_labels_alone_need_no_other_override(tmp_path):
    """``--config-name toy 'expert.labels=[hindsight]'``: eval.methods (auto) follows the labels."""
    results = train(toy(tmp_path, "expert.labels=[hindsight]"))
    assert {"head_hindsight", "random_hindsight", "random1_hindsight", "head_rl", "rule"} <= set(results["methods"])
    assert not {"head_paper", "random_paper", "random1_paper"} & set(results["methods"])
    assert sorted(p.name for p in (tmp_path / "heads").iterdir()) == ["head_hindsight", "head_rl"]


def test_a_head_that_expert_labels_do_not_train_fails_at_start_up(tmp_path):
    with pytest.raises(ConfigError, match=r"'head_paper'.*expert.labels=\['hindsight'\] does not train"):
        train(toy(tmp_path / "run", "expert.labels=[hindsight]", "eval.methods=[none,head_paper]"))
    assert not (tmp_path / "run").exists()


def test_training_moves_every_head_parameter_and_no_backbone_weight(tmp_path, monkeypatch):
    from memctrl.envs.babyai.planner import PlannerBackbone

    starts, backbones = [], []
    real_init, real_backbone = MemoryHead.__init__, PlannerBackbone.__init__

    def recording_init(self, *args, **kwargs):
        real_init(self, *args, **kwargs)
        starts.append({k: v.clone() for k, v in self.state_dict().items()})

    def recording_backbone(self, *args, **kwargs):
        real_backbone(self, *args, **kwargs)
        backbones.append((self, self.encoder._rotation.copy()))  # the encoder's only weights, (D, D)

    monkeypatch.setattr(MemoryHead, "__init__", recording_init)
    monkeypatch.setattr(PlannerBackbone, "__init__", recording_backbone)
    train(toy(tmp_path, "online.init=scratch", "eval.methods=[none]"))
    created = list(starts)  # loading a head below builds one too
    assert len(created) == 3  # head_paper, head_hindsight, head_rl (from scratch)
    for name, start in zip(("head_paper", "head_hindsight", "head_rl"), created, strict=True):
        trained = MemoryHead.from_pretrained(tmp_path / "heads" / name).state_dict()
        for key, value in start.items():
            assert not torch.equal(trained[key], value), f"{name}.{key} did not move"
    ((backbone, rotation),) = backbones
    assert (backbone.encoder._rotation == rotation).all()


def test_bad_config_fails_at_start_up_before_writing_anything(tmp_path):
    with pytest.raises(ConfigError, match="backbone.kind='llama' is not valid"):
        train(toy(tmp_path / "run", "backbone.kind=llama"))
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["online.baseline=foo"], "error: online.baseline='foo' is not valid"),
        (["backbone=hf", "backbone.model=/no/such/model"], "error: backbone=hf with backbone.model='/no/such/model'"),
    ],
)
def test_a_config_error_prints_one_line_and_no_traceback(tmp_path, overrides, message):
    cmd = [sys.executable, "-m", "memctrl.train", "--config-name", "toy", f"output_dir={tmp_path}", *overrides]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120,
                          env={**os.environ, "HYDRA_FULL_ERROR": "0"})  # fmt: skip
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines()[-1].startswith(message)
    assert "Traceback" not in proc.stderr


def test_python_m_memctrl_evaluate_reports_beside_the_run(toy_run):
    out, results = toy_run
    cmd = [sys.executable, "-m", "memctrl.evaluate", "--config-name", "toy", f"output_dir={out}",
           "eval.methods=[none,head_rl]"]  # fmt: skip
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    report = json.loads((out / "evaluate" / "results.json").read_text())
    assert report["methods"] == {
        m: results["methods"][m] for m in ("none", "head_rl")
    }  # read back, same numbers
    assert (
        set(json.loads((out / "results.json").read_text())["methods"]) == METHODS
    )  # the run's own file is kept
    # The held-out validation split: other episodes, reported apart, cached apart.
    proc = subprocess.run([*cmd, "eval.split=val"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    val = json.loads((out / "evaluate_val" / "results.json").read_text())
    assert val["config"]["eval"]["split"] == "val" and set(val["methods"]) == {"none", "head_rl"}
    assert (out / "eval" / "val_h8" / "none.json").is_file()
    assert "on the val split" in (out / "evaluate_val" / "results.md").read_text()


def test_the_horizon_sweep_evaluates_its_methods_at_every_horizon(toy_run):
    """eval.horizons adds the training horizon's column; eval.sweep_methods narrows the sweep to its methods (a
    random control with the head it copies), the main table keeps every method, and a control without its head
    is refused at start-up."""
    out, _ = toy_run
    methods = "eval.methods=[none,complete,head_rl,random_rl]"
    results = evaluate(toy(out, methods, "eval.horizons=[2]", "eval.sweep_methods=[complete,head_rl,random_rl]"))
    assert set(results["methods"]) == {"none", "complete", "head_rl", "random_rl"}
    assert list(results["sweep"]) == ["2", "8"]
    for column in results["sweep"].values():
        assert set(column) == {"complete", "head_rl", "random_rl"}
    assert results["sweep"]["8"]["complete"] == results["methods"]["complete"]  # the training horizon is reused
    assert results["sweep"]["2"]["complete"]["kept_fraction"] == 1.0
    assert "| complete | " in (out / "evaluate" / "results.md").read_text().split("h=2")[1]
    with pytest.raises(ConfigError, match="plays at 'head_rl''s keep rate"):
        evaluate(toy(out, methods, "eval.horizons=[2]", "eval.sweep_methods=[random_rl]"))
    with pytest.raises(ConfigError, match="which eval.methods does not evaluate"):
        evaluate(toy(out, methods, "eval.horizons=[2]", "eval.sweep_methods=[rule]"))


def test_parallel_expert_and_eval_workers_reproduce_one_process(toy_run, tmp_path):
    out, results = toy_run
    parallel = train(toy(tmp_path, "collector.num_workers=2"))
    one = torch.load(out / "expert" / "chunks" / "04_0000.pt", weights_only=True)
    two = torch.load(tmp_path / "expert" / "chunks" / "04_0000.pt", weights_only=True)
    assert one["rows"] == two["rows"]
    for key in ("embedding_paper", "embedding_hindsight"):
        torch.testing.assert_close(one["data"][key], two["data"][key])
    for method in (
        "none",
        "complete",
        "simple",
        "novelty",
    ):  # the random_* controls restart their draws per subset
        assert parallel["methods"][method] == results["methods"][method]


def test_restart_stage_expert_redoes_the_buffer_but_keeps_the_api_cache(tmp_path):
    train(toy(tmp_path, "stage=expert"))
    cached = tmp_path / "expert" / "cache" / "response.json"
    cached.parent.mkdir(parents=True)
    cached.write_text("{}")  # stands for an API expert's paid-for responses
    train(toy(tmp_path, "stage=expert", "restart_stage=expert"))
    assert cached.read_text() == "{}"
    assert (tmp_path / "expert" / "buffer" / "storage_metadata.json").is_file()


def test_rl_from_the_hindsight_head_with_a_critic_resumes_both(tmp_path):
    from memctrl.heads import MemoryHead

    overrides = ("stage=all", "online.init=head_hindsight", "online.baseline=value", "checkpoint.online_every=1",
                 "eval.methods=[none]")  # fmt: skip
    train(toy(tmp_path, *overrides, "online.iterations=1"))
    state = torch.load(tmp_path / "checkpoints" / "head_rl.pt", weights_only=True)
    assert "critic" in state and state["step"] == 1
    start = MemoryHead.from_pretrained(tmp_path / "heads" / "head_hindsight")
    after_one = MemoryHead.from_pretrained(tmp_path / "heads" / "head_rl")
    # μ_RL started from the hindsight head: one Adam step moves it only a little away.
    drift = max(
        (a - b).abs().max().item() for a, b in zip(start.parameters(), after_one.parameters(), strict=True)
    )
    assert 0 < drift < 0.05
    # A longer run on the same directory resumes the online stage from its checkpoint (which holds the critic).
    (tmp_path / "state.json").unlink()  # forget that the stages finished; the checkpoints stay
    train(toy(tmp_path, *overrides, "online.iterations=2"))
    assert torch.load(tmp_path / "checkpoints" / "head_rl.pt", weights_only=True)["step"] == 2


def test_online_stage_with_the_leave_one_out_baseline(tmp_path):
    cfg = toy(tmp_path, "stage=online", "online.baseline=loo", "online.group_size=2", "subsets=[base,spatial]",
              "online.init=scratch")  # fmt: skip
    train(cfg)  # through train.py's env (grouped) and loss (loo); from scratch it needs no earlier stage
    MemoryHead.from_pretrained(tmp_path / "heads" / "head_rl")
    rows = (tmp_path / "logs" / "memctrl" / "scalars" / "train" / "rl_grad_norm.csv").read_text().splitlines()
    norms = [float(row.split(",")[1]) for row in rows]
    assert len(rows) == cfg.online.iterations and all(n > 0 and math.isfinite(n) for n in norms)
