"""The agent recipe end to end on its toy variant: the agent stage trains and saves a neural agent, and every
later stage runs on it through HFBackbone, loaded like any checkpoint."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from memctrl.backbones.hf import HFBackbone
from memctrl.heads import MemoryHead
from memctrl.stages import pipeline_stages, resolve_own_agent, trains_own_agent
from memctrl.train import train

ROOT = Path(__file__).resolve().parents[1]


def agent_toy(out: Path, *overrides: str):
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        return compose(config_name="agent_toy", overrides=[f"output_dir={out}", *overrides])


def test_only_resolving_a_config_names_its_own_agent(tmp_path):
    """Asking whether a run trains its own agent changes nothing; resolve_own_agent fills backbone.model with
    <output_dir>/agent, and a model given on the command line is left as it is (no agent stage)."""
    cfg = agent_toy(tmp_path)
    assert trains_own_agent(cfg) and pipeline_stages(cfg)[0] == "agent"
    assert cfg.backbone.model is None
    assert resolve_own_agent(cfg).backbone.model == str(tmp_path / "agent") and trains_own_agent(cfg)
    given = agent_toy(tmp_path, "backbone.model=/elsewhere/agent")
    assert not trains_own_agent(given) and "agent" not in pipeline_stages(given)
    assert resolve_own_agent(given).backbone.model == "/elsewhere/agent"


@pytest.fixture(scope="module")
def agent_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("agent")
    return out, train(agent_toy(out))


def test_the_agent_stage_trains_the_agent_that_every_later_stage_runs(agent_run):
    out, results = agent_run
    state = json.loads((out / "state.json").read_text())
    assert list(state["stages"]) == ["agent", "expert", "offline", "online", "eval"]
    assert state["stages"]["expert"]["inputs"]["backbone"]  # the expert stage recorded which agent it embedded with
    config = (out / "config.yaml").read_text()
    assert f"model: {out / 'agent'}" in config
    backbone = HFBackbone(str(out / "agent"), prompt="compact", image_size=56)
    for name in ("head_paper", "head_hindsight", "head_rl"):
        assert MemoryHead.from_pretrained(out / "heads" / name).embedding_dim == backbone.embedding_dim
    assert set(results["methods"]) == {"none", "complete", "rule", "head_paper", "head_hindsight", "head_rl",
                                       "random1_hindsight"}  # fmt: skip


def test_a_rerun_reuses_the_agent_and_every_stage(agent_run):
    out, results = agent_run
    weights = out / "agent" / "model.safetensors"
    before = weights.stat().st_mtime_ns
    again = train(agent_toy(out))
    assert weights.stat().st_mtime_ns == before
    assert again["methods"] == results["methods"]


def test_an_agent_trained_before_is_loaded_without_the_agent_stage(agent_run, tmp_path):
    out, _ = agent_run
    run = tmp_path / "reuse"
    train(agent_toy(run, f"backbone.model={out / 'agent'}", "eval.methods=[none,complete]"))
    assert list(json.loads((run / "state.json").read_text())["stages"]) == ["expert", "offline", "online", "eval"]
    assert not (run / "agent").exists()


def test_an_agent_changed_at_the_same_path_reruns_every_stage_that_read_it(agent_run, tmp_path):
    """A run names its agent by content, not by path: new weights at the same directory (an agent re-shipped in
    place) rerun the stages that played or embedded with it and evaluate again; unchanged ones reuse them."""
    import shutil

    from safetensors.torch import load_file, save_file

    out, _ = agent_run
    agent, run = tmp_path / "agent", tmp_path / "run"
    shutil.copytree(out / "agent", agent)
    overrides = (f"backbone.model={agent}", "eval.methods=[none,complete]")
    train(agent_toy(run, *overrides))

    def records():
        state = json.loads((run / "state.json").read_text())["stages"]
        cached = sorted((run / "eval").glob("*/complete.json"))
        recorded = json.loads((run / "results.json").read_text())["provenance"]["backbone_digest"]
        assert recorded == state["expert"]["inputs"]["backbone"]  # results.json names the agent by content too
        return {stage: state[stage]["inputs"].get("backbone") for stage in ("expert", "online")}, \
            json.loads(cached[0].read_text())["key"]  # fmt: skip

    first, buffer = records(), run / "expert" / "buffer"
    built = max(p.stat().st_mtime_ns for p in buffer.rglob("*") if p.is_file())
    train(agent_toy(run, *overrides))
    assert records() == first  # unchanged agent: every stage and the cached evaluation reused
    assert max(p.stat().st_mtime_ns for p in buffer.rglob("*") if p.is_file()) == built

    weights = load_file(agent / "model.safetensors")
    save_file({name: tensor * 1.01 for name, tensor in weights.items()}, agent / "model.safetensors",
              metadata={"format": "pt"})  # fmt: skip
    train(agent_toy(run, *overrides))
    (inputs, key), (first_inputs, first_key) = records(), first
    assert all(inputs[s] and inputs[s] != first_inputs[s] for s in inputs)  # the new content was recorded ...
    assert key != first_key  # ... and the evaluation recomputed, not read from the old agent's cache
    assert max(p.stat().st_mtime_ns for p in buffer.rglob("*") if p.is_file()) > built


def test_counterfactual_labels_on_the_neural_agent(agent_run, tmp_path):
    """The counterfactual stage branches the HF agent's episodes like the planner's and fits its head on them."""
    out, _ = agent_run
    run = tmp_path / "cf"
    train(agent_toy(run, f"backbone.model={out / 'agent'}", "stage=counterfactual",
                    "counterfactual.episodes_per_subset=1", "subsets=[base]",
                    "counterfactual.zero_weight=0.1"))  # fmt: skip  (a toy agent's Δ is all 0: it never succeeds)
    stats = json.loads((run / "counterfactual" / "round_0" / "stats.json").read_text())
    assert stats["samples"] > 0 and stats["agent_calls"] >= stats["samples"]
    head = MemoryHead.from_pretrained(run / "heads" / "head_counterfactual")
    assert head.embedding_dim == HFBackbone(str(out / "agent"), prompt="compact", image_size=56).embedding_dim
