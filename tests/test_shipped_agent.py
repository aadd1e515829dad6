"""The agent shipped in memctrl/agent/shipped/: loads with the Auto classes alone, plays as it did when shipped,
sees no unknown token on val, carries its provenance, and is what configs/agent.yaml plays."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from transformers import AutoModelForImageTextToText, AutoProcessor

from memctrl.agent import data
from memctrl.agent.shipped import (
    PROVENANCE,
    PROVENANCE_FIELDS,
    TRACE,
    backbone_options,
    play_trace,
    shipped_agent,
)
from memctrl.agent.teacher import demonstrations
from memctrl.agent.tokenizer import UNK
from memctrl.backbones import prompts
from memctrl.backbones.decoding import decode_plan
from memctrl.backbones.hf import resize_image
from memctrl.envs.babyai import SUBSETS, BabyAIEBEnv
from memctrl.envs.memory_env import EMPTY_PLAN
from memctrl.memory import MemoryBank, play_memory_step
from memctrl.stages import resolve_own_agent, trains_own_agent

ROOT = Path(__file__).resolve().parents[1]


def test_the_shipped_agent_loads_with_the_auto_classes_alone_and_plays_an_episode():
    """transformers' Auto classes and a plain generate loop, no MemCtrl backbone: a val episode to its end."""
    agent = shipped_agent()
    model = AutoModelForImageTextToText.from_pretrained(agent)
    processor = AutoProcessor.from_pretrained(agent)
    options = backbone_options(agent)
    env = BabyAIEBEnv("base", split="val", resolution=options["image_size"])
    observation, bank, done, readable = env.reset(0), MemoryBank(8), False, 0
    names = list(env.language_skill_set)
    while not done:
        messages, images = prompts.action_messages(observation, env.episode_language_instruction, bank.context(),
                                                   names, style=options["prompt"])  # fmt: skip
        text = processor.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
        inputs = processor(text=[text], images=[[resize_image(images[0], options["image_size"])]],
                           return_tensors="pt", add_special_tokens=False)  # fmt: skip
        with torch.no_grad():
            out = model.generate(**inputs, max_new_tokens=options["max_new_tokens"], do_sample=False)
        answer = processor.tokenizer.decode(out[0, inputs["input_ids"].shape[1] :], skip_special_tokens=True)
        plan = decode_plan(answer, names)
        readable += bool(plan)
        step = play_memory_step(env, bank, observation, plan[0] if plan else EMPTY_PLAN, True, reasoning=answer)
        observation, done = step.observation, step.done
    assert readable >= 1 and observation["env_step"] >= 1  # it answered in its format and the episode ran


def test_the_shipped_agent_plays_as_it_played_when_it_was_shipped():
    agent = shipped_agent()
    recorded = json.loads((agent / TRACE).read_text())
    assert play_trace(agent) == recorded


def test_the_provenance_file_has_every_field():
    provenance = json.loads((shipped_agent() / PROVENANCE).read_text())
    assert set(PROVENANCE_FIELDS) <= set(provenance)
    assert len(provenance["commit"]) == 40 and provenance["steps"] > 0 and provenance["wall_time_min"] > 0
    assert provenance["config"]["pretrain"]["prompt"] == backbone_options(shipped_agent())["prompt"]
    assert provenance["learning_curve"]["answer_loss"] and provenance["val"]


def test_val_prompts_produce_no_unknown_token():
    agent = shipped_agent()
    processor = AutoProcessor.from_pretrained(agent)
    options = backbone_options(agent)
    cfg = SimpleNamespace(**{key: options[key] for key in ("prompt", "describe_observation", "image_size")})
    cfg.reasoning = json.loads((agent / "pretrain.json").read_text()).get("reasoning", False)  # its answers too
    unknown, total, rng = 0, 0, np.random.default_rng(0)
    for subset in SUBSETS:
        env = BabyAIEBEnv(subset, split="val", resolution=options["image_size"])
        for index in range(3):
            demos = demonstrations(env, index, policy="complete", rate=1.0, horizon=None, action_noise=0.3, rng=rng)
            batch = data.encode(processor, demos, cfg)
            real = batch["attention_mask"].bool()
            unknown += int((batch["input_ids"][real] == processor.tokenizer.convert_tokens_to_ids(UNK)).sum())
            total += int(real.sum())
    assert total > 10_000 and unknown == 0


def test_the_agent_config_plays_the_shipped_agent_with_the_options_it_was_trained_for(tmp_path):
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        cfg = compose(config_name="agent", overrides=[f"output_dir={tmp_path}"])
    assert not trains_own_agent(cfg)
    assert resolve_own_agent(cfg).backbone.model == str(shipped_agent())
    trained_for = backbone_options(shipped_agent())
    assert {key: cfg.backbone[key] for key in trained_for} == trained_for
    assert cfg.env.resolution == trained_for["image_size"]


def test_shipping_a_warm_restart_keeps_the_provenance_of_the_agent_it_started_from(tmp_path):
    """``ship`` copies a finished run's agent with its provenance and trace; an agent trained on from another
    (``pretrain.init_from``) carries that agent's whole provenance as ``parent``, read before the target (which
    may be that very agent) is replaced."""
    from omegaconf import OmegaConf

    from memctrl.agent import pretrain
    from memctrl.agent.shipped import ship

    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        cfg = compose(config_name="pretrain_agent", overrides=["pretrain=toy", "pretrain.val_episodes=0",
                                                                "pretrain.steps=4"])  # fmt: skip
    target = tmp_path / "shipped"
    first = tmp_path / "first"
    pretrain(cfg.pretrain, first, seed=0, progress=False)
    OmegaConf.save(cfg, first / "config.yaml")
    ship(first, commit="a" * 40, command="first", target=target)
    assert json.loads((target / PROVENANCE).read_text())["parent"] is None
    cfg.pretrain.init_from = str(target)
    second = tmp_path / "second"
    pretrain(cfg.pretrain, second, seed=0, progress=False)
    OmegaConf.save(cfg, second / "config.yaml")
    load = tmp_path / "load.log"  # as the training scripts sample it: time, then /proc/loadavg's fields
    load.write_text("22:23:11 0.81 0.41 0.16\n22:28:11 3.17 1.87 0.87\n")
    ship(second, commit="b" * 40, command="second", load_log=load, load_note="a second run shared the machine",
         target=target)  # replaces the agent it started from  # fmt: skip
    provenance = json.loads((target / PROVENANCE).read_text())
    assert provenance["load"]["samples"] == 2 and provenance["load"]["mean"] == 1.99
    assert provenance["load"]["max"] == 3.17 and provenance["load"]["note"].endswith("a second run shared the machine")
    assert set(PROVENANCE_FIELDS) <= set(provenance) and provenance["commit"] == "b" * 40
    assert provenance["parent"]["init_from"] == str(target) and provenance["parent"]["commit"] == "a" * 40
    assert provenance["parent"]["command"] == "first" and provenance["parent"]["parent"] is None
    assert json.loads((target / TRACE).read_text())  # the trace of the agent now there


def test_a_warm_restarts_parent_is_read_where_the_run_started_and_a_missing_one_stops(tmp_path):
    """A relative ``pretrain.init_from`` names the parent as the run saw it: it is resolved against the run's
    working directory (Hydra's ``hydra.runtime.cwd``), not today's, where ``memctrl/agent/shipped`` may be another
    agent by now; where no provenance is found there, shipping stops and ships nothing; ``parent`` overrides."""
    import shutil

    import yaml
    from omegaconf import OmegaConf

    from memctrl.agent import pretrain
    from memctrl.agent.shipped import ship
    from memctrl.errors import ConfigError

    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        cfg = compose(config_name="pretrain_agent", overrides=["pretrain=toy", "pretrain.val_episodes=0",
                                                                "pretrain.steps=4"])  # fmt: skip
    first = tmp_path / "first"
    pretrain(cfg.pretrain, first, seed=0, progress=False)
    OmegaConf.save(cfg, first / "config.yaml")
    started = tmp_path / "started_here"
    ship(first, commit="a" * 40, command="elder", target=started / "agents" / "elder")
    with pytest.raises(ConfigError, match=r"--parent .* started from scratch .*nothing was shipped"):
        ship(first, commit="a" * 40, command="elder", target=tmp_path / "claimed",
             parent=started / "agents" / "elder")
    assert not (tmp_path / "claimed").exists()
    ship(first, commit="c" * 40, command="other", target=tmp_path / "other")
    run = tmp_path / "run"  # a warm restart from agents/elder, as the run saw it (its weights do not matter here)
    shutil.copytree(first, run)
    cfg.pretrain.init_from = "agents/elder"
    OmegaConf.save(cfg, run / "config.yaml")
    target = tmp_path / "shipped"
    with pytest.raises(ConfigError, match=r"started from 'agents/elder'.*holds no PROVENANCE.json.*--parent DIR"):
        ship(run, commit="b" * 40, command="run", target=target)  # started elsewhere, and nothing says where
    assert not target.exists()
    (run / ".hydra").mkdir()
    (run / ".hydra" / "hydra.yaml").write_text(yaml.safe_dump({"hydra": {"runtime": {"cwd": str(started)}}}))
    ship(run, commit="b" * 40, command="run", target=target)
    parent = json.loads((target / PROVENANCE).read_text())["parent"]
    assert parent["command"] == "elder" and parent["init_from"] == "agents/elder"
    ship(run, commit="b" * 40, command="run", target=target, parent=tmp_path / "other")
    assert json.loads((target / PROVENANCE).read_text())["parent"]["command"] == "other"


def test_an_unfinished_runs_resume_state_gets_its_provenance_and_a_finished_run_is_shipped_instead(tmp_path):
    """``record_resume_state`` (``--resume-state``) writes the fields of a shipped agent's provenance beside the
    checkpoint of an unfinished run, read off the checkpoint and the run's config, marked unfinished; it refuses a
    finished run (ship that) and a directory without a checkpoint, and resolves the parent as ``ship`` does."""
    import shutil

    import yaml
    from omegaconf import OmegaConf

    from memctrl.agent import pretrain
    from memctrl.agent.pretrain import AGENT_DIR, WORK_DIR
    from memctrl.agent.shipped import record_resume_state, ship
    from memctrl.errors import ConfigError

    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        cfg = compose(config_name="pretrain_agent", overrides=["pretrain=toy", "pretrain.val_episodes=0",
                                                                "pretrain.steps=4", "seed=3"])  # fmt: skip
    finished = tmp_path / "finished"
    pretrain(cfg.pretrain, finished, seed=3, progress=False)
    OmegaConf.save(cfg, finished / "config.yaml")
    with pytest.raises(ConfigError, match="finished run: ship it"):
        record_resume_state(finished, commit="a" * 40, command="x")
    with pytest.raises(ConfigError, match="holds no resume state"):
        record_resume_state(tmp_path / "nothing", commit="a" * 40, command="x")
    started = tmp_path / "cwd"
    ship(finished, commit="a" * 40, command="elder", target=started / "elder")
    run = tmp_path / "run"  # a warm restart from elder, stopped before it finished: a checkpoint and no agent
    shutil.copytree(finished, run)
    shutil.rmtree(run / AGENT_DIR)
    cfg.pretrain.init_from = "elder"
    OmegaConf.save(cfg, run / "config.yaml")
    with pytest.raises(ConfigError, match="holds no PROVENANCE.json"):
        record_resume_state(run, commit="b" * 40, command="resume me")  # where it started is not recorded
    (run / ".hydra").mkdir()
    (run / ".hydra" / "hydra.yaml").write_text(yaml.safe_dump({"hydra": {"runtime": {"cwd": str(started)}}}))
    load = tmp_path / "load.log"
    load.write_text("12:00 1.50 1.2 1.1\n12:05 2.50 2.0 1.9\n")
    out = record_resume_state(run, commit="b" * 40, command="resume me", load_log=load, load_note="a table ran")
    assert out == run / WORK_DIR / PROVENANCE
    provenance = json.loads(out.read_text())
    state = torch.load(run / WORK_DIR / "checkpoint.pt", weights_only=False)
    assert set(PROVENANCE_FIELDS) <= set(provenance) and provenance["status"].startswith("unfinished")
    assert provenance["steps"] == int(state["step"]) == 4 and provenance["seed"] == 3 and provenance["val"] == []
    assert provenance["wall_time_min"] == round(float(state["elapsed"]) / 60, 1)
    assert provenance["machine"]["torch_threads"] == cfg.pretrain.torch_threads  # as the run was configured
    assert provenance["load"]["mean"] == 2.0 and provenance["load"]["note"].endswith("a table ran")
    assert provenance["parent"]["init_from"] == "elder" and provenance["parent"]["command"] == "elder"
    assert not (run / AGENT_DIR).exists()  # nothing shipped, nothing made to look finished
