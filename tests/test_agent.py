"""The agent MemCtrl trains itself (memctrl/agent): tokenizer, toy pretraining, resume and reuse, and the saved
agent played through HFBackbone exactly as any checkpoint. The toy run trains once per session (module fixture)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import open_dict
from transformers import AutoModelForImageTextToText, AutoProcessor

from memctrl.agent import agent_backbone_kwargs, data, pretrain
from memctrl.agent.pretrain import AGENT_DIR, SUMMARY, WORK_DIR
from memctrl.agent.teacher import MEMORY_POLICIES, demonstrations, rule_keep
from memctrl.agent.tokenizer import SPECIAL_TOKENS, build_tokenizer
from memctrl.backbones import prompts
from memctrl.backbones.compact_prompts import compact_answer
from memctrl.backbones.decoding import decode_plan
from memctrl.backbones.hf import HFBackbone
from memctrl.envs.babyai import SUBSETS, BabyAIEBEnv
from memctrl.envs.memory_env import EMPTY_PLAN
from memctrl.memory import MemoryEntry

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
TOY_STEPS = 12


def toy_config(**overrides):
    """``configs/pretrain/toy.yaml`` as ``pretrain_agent.yaml`` composes it; no validation runs (they cost time)."""
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        cfg = compose(config_name="pretrain_agent", overrides=["pretrain=toy", "pretrain.val_episodes=0"])
    for key, value in overrides.items():
        cfg.pretrain[key] = value
    return cfg.pretrain


@pytest.fixture(scope="module")
def toy_run(tmp_path_factory) -> Path:
    output_dir = tmp_path_factory.mktemp("toy")
    pretrain(toy_config(steps=TOY_STEPS), output_dir, seed=0, progress=False)
    return output_dir


@pytest.fixture(scope="module")
def agent(toy_run) -> HFBackbone:
    return HFBackbone(str(toy_run / AGENT_DIR), **agent_backbone_kwargs(toy_config()))


def episode(subset: str = "long_horizon", index: int = 0) -> tuple[BabyAIEBEnv, dict]:
    env = BabyAIEBEnv(subset, split="val", resolution=56)
    return env, env.reset(index)


# --- tokenizer and demonstrations ----------------------------------------------------------------------------------


def test_tokenizer_round_trips_every_action_name_and_the_special_tokens():
    tokenizer = build_tokenizer(data.corpus(toy_config(vocab_episodes=2), seed=0))
    names = set()
    for subset in SUBSETS:
        env = BabyAIEBEnv(subset, split="val", render=False)
        for index in range(3):
            env.reset(index)
            names.update(env.language_skill_set)
    unk = tokenizer.unk_token_id
    for name in sorted(names):
        ids = tokenizer(name, add_special_tokens=False)["input_ids"]
        assert unk not in ids, name
        assert tokenizer.decode(ids) == name
    for token in SPECIAL_TOKENS:
        ids = tokenizer(f"go {token} left", add_special_tokens=False)["input_ids"]
        assert ids[1] == tokenizer.convert_tokens_to_ids(token) and len(ids) == 3  # one token, never split
    # Numbers (step labels, distances, rooms) are one token each; punctuation splits off.
    assert tokenizer.tokenize("Step 17: room (1, 0).") == [
        "step",
        "17",
        ":",
        "room",
        "(",
        "1",
        ",",
        "0",
        ")",
        ".",
    ]


def test_the_teacher_sees_only_the_context_its_memory_policy_built():
    env = BabyAIEBEnv("spatial", split="train", resolution=56)
    rng = np.random.default_rng(0)
    none = demonstrations(env, 3, policy="none", rate=0.0, horizon=None, action_noise=0.0, rng=rng)
    assert all(demo.context == [] for demo in none)
    window = demonstrations(env, 3, policy="complete", rate=1.0, horizon=2, action_noise=0.0, rng=rng)
    assert [len(demo.context) for demo in window[:4]] == [0, 1, 2, 2][: len(window)]
    assert all(demo.action in demo.action_names for demo in none + window)
    assert set(MEMORY_POLICIES) == {"complete", "none", "random", "rule"}


def test_memory_policies_choose_the_contexts_a_chunk_is_drawn_from():
    """``pretrain.memory_policies`` is the list episodes draw their memory policy from: with ``[none]`` no row has a
    context, with ``[complete]`` and one horizon every later step holds one; the default list draws the chunks
    the shipped agent was trained on (the same policies in the same order); an unknown name stops with the valid
    ones."""
    envs = {subset: BabyAIEBEnv(subset, split="train", render=False) for subset in SUBSETS}
    rows = lambda cfg: [row for batch in data.draw_chunk(cfg, envs, 0, 0) for row in batch]  # noqa: E731
    assert all(row.context == [] for row in rows(toy_config(memory_policies=["none"])))
    full = rows(toy_config(memory_policies=["complete"], horizons=[8]))
    assert all(len(row.context) == min(8, row.observation["env_step"]) for row in full)
    steps = lambda cfg: [[(e.step, e.action) for e in row.context] for row in rows(cfg)]  # noqa: E731
    assert list(toy_config().memory_policies) == list(MEMORY_POLICIES)
    assert steps(toy_config()) == steps(toy_config(memory_policies=None))
    with pytest.raises(ValueError, match=r"'always'.*valid policies are \['complete', 'none', 'random', 'rule'\]"):
        pretrain(toy_config(memory_policies=["complete", "always"]), Path("unused"), seed=0, progress=False)


def test_memory_goal_repeat_draws_the_steps_whose_goal_only_the_memory_shows_that_many_times():
    """``pretrain.memory_goal_repeat``: a chunk holds each demonstration whose goal's object was seen before but
    is not in view (``from_memory``) that many times in a row and every other one once; 1 draws the chunk as
    before the key existed; anything but a whole number >= 1 stops with what is valid."""
    envs = {subset: BabyAIEBEnv(subset, split="train", render=False) for subset in SUBSETS}
    rows = lambda cfg: [row for batch in data.draw_chunk(cfg, envs, 0, 0) for row in batch]  # noqa: E731
    chunk = {"memory_policies": ["complete"], "horizons": [8], "steps_per_chunk": 30}  # 240 rows
    plain = rows(toy_config(**chunk))
    older = toy_config(**chunk)
    with open_dict(older):
        del older["memory_goal_repeat"]  # a config written before the key
    signature = lambda rs: [(r.observation["env_step"], r.action, len(r.context)) for r in rs]  # noqa: E731
    assert signature(rows(older)) == signature(plain)
    demos = demonstrations(BabyAIEBEnv("long_horizon", split="train", render=False), 2, policy="complete",
                           rate=1.0, horizon=4, action_noise=0.0, rng=np.random.default_rng(0))  # fmt: skip
    memory = [demo for demo in demos if demo.from_memory]
    assert memory and all(demo.seen < demo.observation["env_step"] for demo in memory)
    tripled = data.repeated(demos, 3)
    assert len(tripled) == len(demos) + 2 * len(memory)
    assert [d for d in tripled if not d.from_memory] == [d for d in demos if not d.from_memory]
    assert all(tripled.count(demo) == 3 for demo in memory) and data.repeated(demos, 1) is demos
    share = lambda rs: sum(r.from_memory for r in rs) / len(rs)  # noqa: E731
    repeated = rows(toy_config(**chunk, memory_goal_repeat=4))
    assert len(repeated) == len(plain) and share(repeated) > share(plain) > 0
    for bad in (0, 1.5, True, "2"):
        with pytest.raises(ValueError, match=r"memory_goal_repeat=.* must be a whole number >= 1"):
            pretrain(toy_config(memory_goal_repeat=bad), Path("unused"), seed=0, progress=False)


def test_with_an_actor_the_agent_plays_and_the_teacher_only_labels():
    """DAgger: every executed action is the actor's (the complete memory records what was executed), while each
    demonstration's label is the teacher's action in the state the actor reached."""
    env = BabyAIEBEnv("base", split="train", resolution=56)
    shown = []

    def actor(observation, instruction, context, names):
        shown.append((observation["env_step"], len(context)))
        return "turn left"

    demos = demonstrations(
        env, 5, policy="complete", rate=1.0, horizon=None, action_noise=1.0, rng=np.random.default_rng(0),
        actor=actor,
    )  # fmt: skip
    assert len(shown) == len(demos) > 1  # the actor chose every step, and action_noise did not replace it
    assert [entry.action for entry in demos[-1].context] == ["turn left"] * (len(demos) - 1)
    assert [step for step, _ in shown] == [demo.observation["env_step"] for demo in demos]
    labels = {demo.action for demo in demos}
    assert labels <= set(demos[0].action_names) and labels != {"turn left"}  # the teacher would not spin


def test_episodes_played_in_lockstep_are_the_episodes_played_one_by_one():
    """``play_episodes``: agent-played episodes advance together, one batched actor call per step, and each ends
    exactly as it would alone with the same random stream; the batch shrinks as episodes end."""
    from memctrl.agent.teacher import play_episodes, teacher_episode

    def policy_of(observation, instruction, context, names):  # deterministic, and state-dependent
        return names[(observation["env_step"] + len(context)) % len(names)]

    specs = [("base", 1), ("spatial", 2), ("long_horizon", 0), ("base", 4)]
    alone = [
        demonstrations(BabyAIEBEnv(subset, split="train", resolution=56), index, policy="random", rate=0.5,
                       horizon=4, action_noise=0.0, rng=np.random.default_rng(k), actor=policy_of)
        for k, (subset, index) in enumerate(specs)
    ]  # fmt: skip
    batches = []

    def batch_actor(states):
        batches.append(len(states))
        return [policy_of(*state) for state in states]

    games = [
        teacher_episode(BabyAIEBEnv(subset, split="train", resolution=56), index, policy="random", rate=0.5,
                        horizon=4, action_noise=0.0, rng=np.random.default_rng(k), played=True)
        for k, (subset, index) in enumerate(specs)
    ]  # fmt: skip
    together = play_episodes(games, batch_actor)
    for one, other in zip(alone, together, strict=True):
        assert [(d.action, d.goal, len(d.context), d.observation["env_step"]) for d in one] == [
            (d.action, d.goal, len(d.context), d.observation["env_step"]) for d in other
        ]
    assert batches[0] == len(specs) and batches == sorted(batches, reverse=True)
    assert sum(batches) == sum(len(one) for one in alone)
    with pytest.raises(ValueError, match="needs an actor"):
        play_episodes([teacher_episode(BabyAIEBEnv("base", split="train", resolution=56), 0, policy="none",
                                       rate=0.0, horizon=2, action_noise=0.0, rng=np.random.default_rng(0),
                                       played=True)])  # fmt: skip


def test_a_dagger_chunk_plays_the_agents_episodes_in_batches_at_its_share():
    """``draw_chunk`` with an actor: about ``dagger_share`` of the episodes are the agent's, played
    ``dagger_batch`` at a time; at share 0 the chunk is the teacher's alone."""
    envs = {subset: BabyAIEBEnv(subset, split="train", resolution=56) for subset in SUBSETS}
    cfg = toy_config(dagger_share=0.5, dagger_batch=4, steps_per_chunk=8)
    batches, executed = [], []

    def batch_actor(states):
        batches.append(len(states))
        executed.extend(id(state[0]) for state in states)
        return ["turn left"] * len(states)

    rows = [row for batch in data.draw_chunk(cfg, envs, 0, 0, batch_actor) for row in batch]
    assert len(rows) == cfg.steps_per_chunk * cfg.batch_size and max(batches) <= 4 and batches[0] > 1
    by_agent = sum(id(row.observation) in set(executed) for row in rows)
    assert 0.2 < by_agent / len(rows) < 0.95  # the agent's share of the rows drawn (a spinning agent plays long)
    calls = len(batches)
    cfg.dagger_share = 0.0
    teacher_only = [row for batch in data.draw_chunk(cfg, envs, 0, 0, batch_actor) for row in batch]
    assert len(batches) == calls and len(teacher_only) == len(rows)  # at share 0 the actor is never called


def test_dagger_pretraining_plays_the_agent_it_is_training(tmp_path):
    pretrain(toy_config(steps=6, dagger_share=1.0, dagger_start=0.5), tmp_path, seed=0, progress=False)
    summary = json.loads((tmp_path / AGENT_DIR / SUMMARY).read_text())
    # Chunks are 6 steps in the toy: the first chunk (step 0) is the teacher's, DAgger starts at half the budget.
    assert summary["dagger_from_step"] is None
    pretrain(toy_config(steps=12, dagger_share=1.0, dagger_start=0.5), tmp_path / "b", seed=0, progress=False)
    summary = json.loads((tmp_path / "b" / AGENT_DIR / SUMMARY).read_text())
    assert summary["dagger_from_step"] == 6 and summary["steps"] == 12
    assert (tmp_path / "b" / WORK_DIR / "dagger_agent" / "config.json").is_file()


def test_rule_keeps_the_first_step_new_objects_and_door_passages():
    seen = {"objects": [{"name": "red ball"}]}
    first = MemoryEntry({"objects": []}, "turn left", "", step=0)
    again = MemoryEntry(seen, "turn left", "", step=3)
    door = MemoryEntry({"objects": []}, "go through the red door", "", step=4)
    assert rule_keep(first, []) and rule_keep(door, [])
    assert rule_keep(again, []) and not rule_keep(again, [MemoryEntry(seen, "turn left", "", step=1)])


# --- pretraining: save, load, resume, reuse ------------------------------------------------------------------------


def test_toy_pretraining_saves_an_agent_that_loads_like_any_checkpoint(toy_run, agent):
    directory = toy_run / AGENT_DIR
    summary = json.loads((directory / SUMMARY).read_text())
    assert summary["steps"] == TOY_STEPS
    assert summary["loss_last"] < summary["loss_first"]  # behaviour cloning learns
    model = AutoModelForImageTextToText.from_pretrained(directory, trust_remote_code=False)
    processor = AutoProcessor.from_pretrained(directory, trust_remote_code=False)
    assert type(model).__name__ == "LlavaForConditionalGeneration"
    assert processor.tokenizer.convert_ids_to_tokens(model.config.image_token_id) == "<image>"
    assert agent.embedding_dim == model.config.text_config.hidden_size == 32
    env, observation = episode()
    texts, embeddings = agent.act_and_embed(
        [observation], [env.episode_language_instruction], [[]], [env.language_skill_set]
    )
    assert embeddings.shape == (1, 32) and isinstance(texts[0], str)


def test_a_killed_run_resumes_at_its_checkpoint_step(toy_run, tmp_path, monkeypatch, capsys):
    cfg = toy_config(steps=TOY_STEPS)
    calls = {"n": 0}
    encode = data.encode

    def dies_after_eight_steps(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] > 8:
            raise KeyboardInterrupt  # the run is killed during step 9
        return encode(*args, **kwargs)

    monkeypatch.setattr(data, "encode", dies_after_eight_steps)
    with pytest.raises(KeyboardInterrupt):
        pretrain(cfg, tmp_path, seed=0, progress=False)
    assert not (tmp_path / AGENT_DIR).exists()  # nothing half-saved
    monkeypatch.setattr(data, "encode", encode)
    pretrain(cfg, tmp_path, seed=0, progress=False)
    assert "resuming at step 8 of 12" in capsys.readouterr().out
    resumed = torch.load(tmp_path / WORK_DIR / "checkpoint.pt", weights_only=True)
    straight = torch.load(toy_run / WORK_DIR / "checkpoint.pt", weights_only=True)
    # The same batches in the same order: the resumed run ends where the uninterrupted one did.
    assert resumed["step"] == straight["step"] == TOY_STEPS
    assert resumed["losses"] == pytest.approx(straight["losses"], rel=1e-4)
    for name, tensor in straight["model"].items():
        torch.testing.assert_close(resumed["model"][name], tensor, rtol=1e-4, atol=1e-5)


def test_a_resumed_dagger_run_records_where_dagger_began_in_its_first_part(tmp_path, monkeypatch):
    """``dagger_from_step`` and ``resumed_at_steps`` cover every part of a resumed run: a run killed after DAgger
    began and resumed records the step DAgger began before the kill (it once recorded the resume step); a checkpoint
    from before the record says the steps before it are unknown rather than claiming a later start."""
    from memctrl.checkpoint import save_checkpoint

    cfg = toy_config(steps=TOY_STEPS, dagger_share=1.0, dagger_start=0.0)
    pretrain(cfg, tmp_path / "straight", seed=0, progress=False)
    straight = json.loads((tmp_path / "straight" / AGENT_DIR / SUMMARY).read_text())
    assert straight["dagger_from_step"] == 0 and straight["resumed_at_steps"] == []
    encode, calls = data.encode, {"n": 0}

    def dies_after_eight_steps(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] > 8:
            raise KeyboardInterrupt
        return encode(*args, **kwargs)

    for name in ("killed", "old"):
        calls["n"] = 0
        monkeypatch.setattr(data, "encode", dies_after_eight_steps)
        with pytest.raises(KeyboardInterrupt):
            pretrain(cfg, tmp_path / name, seed=0, progress=False)
        monkeypatch.setattr(data, "encode", encode)
        if name == "old":  # a checkpoint written before the record existed
            checkpoint = tmp_path / name / WORK_DIR / "checkpoint.pt"
            state = torch.load(checkpoint, weights_only=True)
            del state["record"]
            save_checkpoint(checkpoint, state)
        pretrain(cfg, tmp_path / name, seed=0, progress=False)
    killed = json.loads((tmp_path / "killed" / AGENT_DIR / SUMMARY).read_text())
    assert killed["dagger_from_step"] == 0 and killed["resumed_at_steps"] == [8]
    assert "dagger_unrecorded_before_step" not in killed
    old = json.loads((tmp_path / "old" / AGENT_DIR / SUMMARY).read_text())
    assert old["dagger_unrecorded_before_step"] == 8 and old["resumed_at_steps"] == [8]
    assert old["dagger_from_step"] == 8  # the first DAgger step it saw, flagged as counting only steps 8 on
    # The flag lives in the checkpoint's record, so a later resume of that run keeps it.
    assert json.loads(torch.load(tmp_path / "old" / WORK_DIR / "checkpoint.pt", weights_only=True)["record"]) == {
        "dagger_from": 8, "resumed_at": [8], "unrecorded_before": 8}


def test_a_finished_agent_is_reused_not_retrained(toy_run, monkeypatch, capsys):
    weights = toy_run / AGENT_DIR / "model.safetensors"
    before = weights.stat().st_mtime_ns
    monkeypatch.setattr(data, "encode", lambda *a, **k: pytest.fail("a finished agent was retrained"))
    assert pretrain(toy_config(steps=TOY_STEPS), toy_run, seed=0, progress=False) == toy_run / AGENT_DIR
    assert weights.stat().st_mtime_ns == before and "reusing the finished agent" in capsys.readouterr().out


def test_other_settings_stop_a_reuse_or_a_resume_naming_each_changed_key(toy_run, tmp_path, monkeypatch):
    from memctrl.errors import ConfigError

    weights = toy_run / AGENT_DIR / "model.safetensors"
    before = weights.read_bytes()
    monkeypatch.setattr(data, "encode", lambda *a, **k: pytest.fail("a run with other settings trained"))
    with pytest.raises(ConfigError, match=r"steps: 12 -> 24.*nothing was changed"):
        pretrain(toy_config(steps=TOY_STEPS * 2), toy_run, seed=0, progress=False)
    assert weights.read_bytes() == before
    # An unfinished run: its checkpoint records the settings too (the seed among them).
    shutil.copytree(toy_run / WORK_DIR, tmp_path / WORK_DIR)
    checkpoint = (tmp_path / WORK_DIR / "checkpoint.pt").read_bytes()
    with pytest.raises(ConfigError, match=r"lr: .* -> 0\.5; seed: 0 -> 1"):
        pretrain(toy_config(steps=TOY_STEPS, lr=0.5), tmp_path, seed=1, progress=False)
    assert (tmp_path / WORK_DIR / "checkpoint.pt").read_bytes() == checkpoint
    assert not (tmp_path / AGENT_DIR).exists()


def test_a_checkpoint_from_before_dagger_batch_resumes_without_dagger_and_stops_with_it(toy_run, tmp_path):
    from memctrl.agent.pretrain import _check_settings
    from memctrl.errors import ConfigError

    state = torch.load(toy_run / WORK_DIR / "checkpoint.pt", weights_only=True)
    settings = json.loads(state["settings"])
    assert settings["dagger_share"] == 0.0 and "dagger_batch" in settings
    old = {key: value for key, value in settings.items() if key != "dagger_batch"}  # as written before 2026-12-25
    _check_settings(json.dumps(old), settings, tmp_path, "resumed")  # no DAgger: the key changes nothing
    with pytest.raises(ConfigError, match=r"dagger_batch: None -> 8"):
        _check_settings(json.dumps({**old, "dagger_share": 0.5}), {**settings, "dagger_share": 0.5}, tmp_path, "resumed")


def test_a_checkpoint_from_before_an_added_setting_resumes_with_its_old_value_and_stops_for_another(toy_run, tmp_path):
    """``pretrain.sighting`` and ``pretrain.memory_goal_repeat`` came after the shipped pieces were recorded: a
    record without one had its old value (``ADDED_SETTINGS``: no sighting, each demonstration once)."""
    from memctrl.agent.pretrain import ADDED_SETTINGS, _check_settings
    from memctrl.errors import ConfigError

    state = torch.load(toy_run / WORK_DIR / "checkpoint.pt", weights_only=True)
    settings = json.loads(state["settings"])
    assert ADDED_SETTINGS == {"sighting": False, "memory_goal_repeat": 1}
    for key, before, other in (("sighting", False, True), ("memory_goal_repeat", 1, 3)):
        assert settings[key] == before
        old = {name: value for name, value in settings.items() if name != key}  # as recorded before it existed
        _check_settings(json.dumps(old), settings, tmp_path, "resumed")
        with pytest.raises(ConfigError, match=rf"{key}: {before} -> {other}"):
            _check_settings(json.dumps(old), {**settings, key: other}, tmp_path, "resumed")


def test_the_command_line_states_other_settings_in_one_line_and_exits_2(toy_run):
    import subprocess
    import sys

    command = [sys.executable, "-m", "memctrl.pretrain_agent", "pretrain=toy", "pretrain.val_episodes=0",
               f"pretrain.steps={TOY_STEPS * 2}", f"output_dir={toy_run}"]  # fmt: skip
    done = subprocess.run(command, capture_output=True, text=True, timeout=120, cwd=CONFIGS.parent)
    assert done.returncode == 2, done.stderr[-2000:]
    assert "steps: 12 -> 24" in done.stderr and "Traceback" not in done.stderr


def test_play_needs_the_agents_options_and_takes_them_from_a_finished_agent_for_a_snapshot(toy_run, tmp_path):
    import json
    import subprocess
    import sys

    snapshot = tmp_path / "snapshot"  # as <output_dir>/pretrain/val_agent: the weights without pretrain.json
    shutil.copytree(toy_run / AGENT_DIR, snapshot)
    (snapshot / "pretrain.json").unlink()
    command = [sys.executable, "-m", "memctrl.agent.play", "--agent", str(snapshot), "--episodes", "1",
               "--gates", "none", "--horizon", "2"]  # fmt: skip
    refused = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert refused.returncode == 2 and "Traceback" not in refused.stderr
    assert "pretrain.json does not exist" in refused.stderr and "--options-from" in refused.stderr
    played = subprocess.run(command + ["--options-from", str(toy_run / AGENT_DIR), "--goals", "--split", "train"],
                            capture_output=True, text=True, timeout=300)  # fmt: skip
    assert played.returncode == 0, played.stderr[-2000:]
    record, goals = (json.loads(line) for line in played.stdout.strip().splitlines()[-2:])
    assert record["gate"] == "none" and record["prompt"] == toy_config().prompt and 0.0 <= record["mean"] <= 1.0
    assert record["split"] == goals["split"] == "train" and goals["goal_recall"]["steps"] > 0  # the toy agent states no goal: recall 0
    assert goals["goal_recall"]["in view"]["recall"] == 0.0


def test_play_records_each_episode_and_pairs_two_agents_on_the_same_episodes(toy_run, tmp_path):
    import json
    import subprocess
    import sys

    command = [sys.executable, "-m", "memctrl.agent.play", "--agent", str(toy_run / AGENT_DIR), "--episodes", "2",
               "--gates", "complete", "--horizon", "2"]  # fmt: skip
    first = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stderr[-2000:]
    saved = tmp_path / "first.jsonl"
    saved.write_text(first.stdout)
    record = json.loads(first.stdout.strip().splitlines()[-1])
    assert {s: len(v) for s, v in record["outcomes"].items()} == {s: 2 for s in SUBSETS}
    assert record["mean"] == pytest.approx(sum(map(sum, record["outcomes"].values())) / 10, abs=1e-3)
    again = subprocess.run(command + ["--against", str(saved)], capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr[-2000:]
    paired = json.loads(again.stdout.strip().splitlines()[-1])
    assert paired["outcomes"] == record["outcomes"]  # greedy play on fixed episodes: the same agent, the same result
    assert paired["minus_against"]["diff"] == 0.0 and paired["minus_against"]["episodes"] == 10
    # A record of other episodes (another horizon) is refused in one line naming what the file holds.
    other = subprocess.run(command[:-1] + ["4", "--against", str(saved)], capture_output=True, text=True,
                           timeout=300)  # fmt: skip
    assert other.returncode == 2 and "Traceback" not in other.stderr
    assert "no record of split 'val', gate 'complete', horizon 4" in other.stderr and "2)]" in other.stderr


# --- the agent through HFBackbone ----------------------------------------------------------------------------------


def kept(env: BabyAIEBEnv, observation: dict, steps: int) -> tuple[list[MemoryEntry], dict]:
    """``steps`` turns, every one kept: a context and the observation after it."""
    context = []
    for _ in range(steps):
        after, _, _, info = env.step("turn left")
        context.append(
            MemoryEntry(observation, "turn left", info["env_feedback"], step=observation["env_step"])
        )
        observation = after
    return context, observation


@pytest.mark.parametrize("span", ["observation", "context"])
def test_compact_prompt_embedding_is_the_one_act_and_embed_gives(toy_run, span):
    backbone = HFBackbone(
        str(toy_run / AGENT_DIR), **agent_backbone_kwargs(toy_config()), embedding_span=span
    )
    env, observation = episode()
    context, observation = kept(env, observation, 3)
    instruction, names = env.episode_language_instruction, env.language_skill_set
    _, embeddings = backbone.act_and_embed(
        [observation] * 2, [instruction] * 2, [context, context[:1]], [names] * 2
    )
    torch.testing.assert_close(
        backbone.embed(observation, instruction, context), embeddings[0], atol=1e-5, rtol=1e-4
    )
    torch.testing.assert_close(
        backbone.embed_batch([observation], [instruction], [context[:1]])[0],
        embeddings[1],
        atol=1e-5,
        rtol=1e-4,
    )
    # What the span reads: the context moves the embedding only when the span covers it.
    assert torch.allclose(embeddings[0], embeddings[1]) == (span == "observation")


def test_training_prompts_are_the_ones_hfbackbone_sends(agent, toy_run):
    """data.encode renders a demonstration exactly as the agent's HFBackbone prompts it, answer appended."""
    env, observation = episode()
    context, observation = kept(env, observation, 2)
    demo = data.Demonstration(
        observation, env.episode_language_instruction, context, env.language_skill_set, "turn right"
    )
    batch = data.encode(AutoProcessor.from_pretrained(toy_run / AGENT_DIR), [demo], toy_config())
    sent = agent._encode(
        [prompts.action_messages(observation, demo.instruction, context, demo.action_names, style=toy_config().prompt)]
    )
    prompt_len = sent["input_ids"].shape[1]
    assert torch.equal(batch["input_ids"][0, :prompt_len], sent["input_ids"][0])
    torch.testing.assert_close(batch["pixel_values"], sent["pixel_values"])
    answer = batch["input_ids"][0, batch["labels"][0] != data.IGNORE]
    assert decode_plan(
        agent.processor.tokenizer.decode(answer, skip_special_tokens=True), demo.action_names
    ) == ["turn right"]


def test_training_losses_match_the_models_own_with_the_padding_mask(toy_run):
    """data.losses leaves the padding mask out (right padding, causal mask): its answer loss and gradient equal the
    model's own masked loss on rows whose contexts differ in length. The prompt loss reads the prompt's text
    tokens only (no image slot, no pad, no answer token) and adds to the answer's at its weight."""
    env, observation = episode()
    demos = []
    for keep in (0, 2, 4):
        context, now = kept(env, observation, keep)
        demos.append(
            data.Demonstration(now, env.episode_language_instruction, context, env.language_skill_set, "turn left")
        )
    processor = AutoProcessor.from_pretrained(toy_run / AGENT_DIR)
    batch = data.encode(processor, demos, toy_config())
    assert not batch["attention_mask"].all(), "the rows should differ in length"
    model = AutoModelForImageTextToText.from_pretrained(toy_run / AGENT_DIR)
    model.config._attn_implementation = "sdpa"
    results = []
    for forward in (lambda: (model(**batch).loss,) * 2, lambda: data.losses(model, processor, batch, 0.0)):
        model.zero_grad()
        loss, answer = forward()
        loss.backward()
        results.append((loss.detach(), answer.detach(), model.get_input_embeddings().weight.grad.clone()))
    for masked, unmasked in zip(results[0], results[1], strict=True):
        torch.testing.assert_close(masked, unmasked)

    targets = data.prompt_labels(processor, batch)
    image = processor.tokenizer.convert_tokens_to_ids("<image>")
    real = batch["attention_mask"].bool()
    assert torch.equal(targets != data.IGNORE, real & (batch["labels"] == data.IGNORE) & (batch["input_ids"] != image))
    assert (batch["input_ids"] == image).any() and (targets != data.IGNORE).sum() > (batch["labels"] != data.IGNORE).sum()
    with torch.no_grad():
        total, answer = data.losses(model, processor, batch, 0.5)
    assert answer == results[1][1] and total > answer


def test_without_description_the_agent_gets_only_the_image():
    env, observation = episode()
    args = (observation, env.episode_language_instruction, [], env.language_skill_set)
    with_text, _ = prompts.action_messages(*args, style="compact")
    without, images = prompts.action_messages(*args, style="compact", describe_observation=False)
    assert observation["description"] in with_text[0]["content"][0]["text"]
    assert all(observation["description"] not in item.get("text", "") for item in without[0]["content"])
    assert [item["type"] for item in without[0]["content"]] == ["text", "image", "text", "text"]
    assert images[0] is observation["head_rgb"]


def test_malformed_agent_output_is_an_invalid_action_never_a_crash(agent):
    env, observation = episode("base")
    names = env.language_skill_set
    for text in [
        "",
        "executable _ plan : [ navigate to the",
        "[ ] ] [",
        "<unk> <unk>",
        "[ pick up the ]",
        "[" * 80,
    ]:
        assert decode_plan(text, names) == []
    # The untrained toy agent's own answer: whatever it says is either a listed action or an invalid one.
    text = agent.act(observation, env.episode_language_instruction, [], names)
    plan = decode_plan(text, names)
    assert all(name in names for name in plan)
    _, _, _, info = env.step(plan[0] if plan else EMPTY_PLAN, context=[])
    if not plan:
        assert info["last_action_success"] == 0.0 and "not an action of this episode" in info["env_feedback"]


@pytest.mark.parametrize("span", ["observation", "context"])
def test_one_prefill_per_step_on_the_trained_agent(toy_run, span):
    from test_hf_backbone import CallCounter

    backbone = HFBackbone(
        str(toy_run / AGENT_DIR), **agent_backbone_kwargs(toy_config()), embedding_span=span, prefix_cache=False
    )
    env, observation = episode()
    context, observation = kept(env, observation, 2)
    args = (
        [observation] * 2,
        [env.episode_language_instruction] * 2,
        [context, []],
        [env.language_skill_set] * 2,
    )
    chats = [prompts.action_messages(*row, style=toy_config().prompt) for row in zip(*args, strict=True)]
    prompt_len = backbone._encode(chats)["input_ids"].shape[1]
    text_calls = CallCounter(backbone.model.model.language_model)
    vision_calls = CallCounter(backbone.model.model.vision_tower)
    try:
        backbone.act_and_embed(*args)
    finally:
        text_calls.handle.remove()
        vision_calls.handle.remove()
    assert text_calls.lengths[0] == prompt_len and set(text_calls.lengths[1:]) <= {1}
    assert len(text_calls.lengths) <= backbone.max_new_tokens and len(vision_calls.lengths) == 1


def test_teacher_agreement_splits_by_the_teachers_skill():
    """An agent that always turns left agrees exactly on the teacher's left turns, and nowhere else."""
    from memctrl.agent.play import teacher_agreement

    class TurnLeft:
        def act_and_embed(self, observations, instructions, contexts, action_names):
            return [compact_answer("turn left")] * len(observations), torch.zeros(len(observations), 4)

    rates = teacher_agreement(TurnLeft(), split="val", episodes=1, horizon=8, resolution=56)
    by_skill = rates["by_skill"]
    assert by_skill["turn left"]["agreement"] == 1.0
    assert all(v["agreement"] == 0.0 for k, v in by_skill.items() if k != "turn left")
    assert rates["right_skill"] == pytest.approx(by_skill["turn left"]["share"])
    assert sum(v["share"] for v in by_skill.values()) == pytest.approx(1.0)
    assert 0.0 < by_skill["turn left"]["share"] < 1.0 and set(SUBSETS) <= set(rates)


def test_goal_recall_reads_the_stated_goal_and_splits_steps_by_where_the_goals_object_is():
    """An agent that states the teacher's own goal (the teacher itself, answering in the reasoned format) recalls
    every goal; one that always explores recalls none but ``explore``; the kinds of step cover every step."""
    from memctrl.agent.play import GOAL_KINDS, goal_recall
    from memctrl.agent.teacher import sighting
    from memctrl.backbones.compact_prompts import stated_goal
    from memctrl.envs.babyai.planner_policy import ContextPlanner, PlannerConfig

    assert stated_goal("goal : pick up the red ball . executable_plan : [ pick up the red ball ]") == (
        "pick up the red ball"
    )
    assert stated_goal("executable_plan: [turn left]") is None and stated_goal("") is None

    class Reasoner:
        def __init__(self, explore_only: bool, sighting: bool = False):
            self.explore_only, self.sighting = explore_only, sighting
            self.planner = ContextPlanner(PlannerConfig(p_random_action=0.0, p_hallucinate=0.0, p_distract=0.0))

        def act_and_embed(self, observations, instructions, contexts, action_names):
            texts = []
            for state in zip(observations, instructions, contexts, action_names, strict=True):
                response, goal = self.planner.act_with_goal(*state)
                action = response["executable_plan"][0]["action_name"]
                said = "explore" if self.explore_only else goal
                seen = sighting(said, state[0], state[2]) if self.sighting else None
                texts.append(compact_answer(action, said, seen))
            return texts, torch.zeros(len(texts), 1)

    teacher_like = goal_recall(Reasoner(False), split="val", episodes=2)
    assert set(GOAL_KINDS) <= teacher_like.keys() and teacher_like["steps"] > 20
    assert sum(teacher_like[kind]["share"] for kind in GOAL_KINDS) == pytest.approx(1.0)
    assert teacher_like["in memory only"]["share"] > 0 and teacher_like["in view"]["share"] > 0
    for kind in GOAL_KINDS:
        if teacher_like[kind]["share"]:
            assert teacher_like[kind]["recall"] == 1.0
    # Off exploration the teacher draws no coin, so stating its goal it takes its action too.
    assert teacher_like["in memory only"]["action_given_goal"] == 1.0
    assert teacher_like["in memory only"]["sighting_given_goal"] == 0.0  # it says no step
    pointer = goal_recall(Reasoner(False, sighting=True), split="val", episodes=2)
    assert all(pointer[kind]["sighting_given_goal"] == 1.0 for kind in GOAL_KINDS if pointer[kind]["share"])
    explorer = goal_recall(Reasoner(True), split="val", episodes=2)
    assert explorer["explore"]["recall"] == 1.0
    assert explorer["in view"]["recall"] == 0.0 and explorer["in memory only"]["explores"] == 1.0


def test_a_warm_restart_starts_from_the_trained_agents_vocabulary_and_weights(toy_run, tmp_path):
    """``pretrain.init_from``: another schedule on a trained agent. At lr 0 its weights stay the source's."""
    from safetensors.torch import load_file

    source = toy_run / AGENT_DIR
    warm = pretrain(toy_config(steps=2, lr=0.0, min_lr=0.0, init_from=str(source)), tmp_path, seed=1, progress=False)
    assert (warm / "tokenizer.json").read_text() == (source / "tokenizer.json").read_text()
    before, after = load_file(source / "model.safetensors"), load_file(warm / "model.safetensors")
    assert before.keys() == after.keys() and all(torch.equal(before[k], after[k]) for k in before)
    assert json.loads((warm / "pretrain.json").read_text())["init_from"] == str(source)


def test_a_warm_restart_can_grow_the_decoder_and_the_grown_agent_plays_exactly_as_the_trained_one(toy_run, tmp_path):
    """``pretrain.model.layers`` a multiple of the trained agent's: each trained layer is followed by identity layers
    (zero output projections), so before any update the grown agent answers and embeds as the trained one did."""
    source = toy_run / AGENT_DIR
    cfg = toy_config(steps=2, lr=0.0, min_lr=0.0, init_from=str(source))
    cfg.model.layers = 2 * toy_config().model.layers
    grown = pretrain(cfg, tmp_path / "grown", seed=1, progress=False)
    model = AutoModelForImageTextToText.from_pretrained(grown)
    assert model.config.text_config.num_hidden_layers == 4
    layers = model.model.language_model.layers
    assert not layers[1].self_attn.o_proj.weight.any() and not layers[3].mlp.down_proj.weight.any()
    assert layers[2].self_attn.o_proj.weight.any()  # the trained second layer, moved to index 2
    env, observation = episode("spatial", 1)
    names = list(env.language_skill_set)
    args = ([observation], [env.episode_language_instruction], [[]], [names])
    kwargs = agent_backbone_kwargs(toy_config())
    (text, *_), embedding = HFBackbone(str(source), **kwargs).act_and_embed(*args)
    (grown_text, *_), grown_embedding = HFBackbone(str(grown), **kwargs).act_and_embed(*args)
    assert grown_text == text
    torch.testing.assert_close(grown_embedding, embedding, rtol=1e-5, atol=1e-5)
    cfg.model.layers = 3
    with pytest.raises(ValueError, match="multiple of 2"):
        pretrain(cfg, tmp_path / "odd", seed=1, progress=False)


# --- the reasoning step (pretrain.reasoning) ---------------------------------------------------------------------


def test_the_teacher_states_its_current_goal_with_the_objects_it_resolved():
    """ContextPlanner.act_with_goal: the response act gives, and the goal it pursues: ``"explore"`` while the object
    it acts on next is unknown, else the goal's verb and object; a goal finished moves it to the next one."""
    from memctrl.envs.babyai.planner_policy import EXPLORE, ContextPlanner, PlannerConfig

    env = BabyAIEBEnv("long_horizon", split="train", render=False)
    demos = demonstrations(env, 2, policy="complete", rate=1.0, horizon=None, action_noise=0.0,
                           rng=np.random.default_rng(0))  # fmt: skip
    goals = [demo.goal for demo in demos]
    assert EXPLORE in goals and len(set(goals)) >= 3  # it explores, then pursues several goals in turn
    for demo in demos:
        assert demo.goal == EXPLORE or demo.goal.startswith(("go to the", "pick up the", "open the", "put the"))
        if demo.goal.startswith(("pick up the", "open the", "go to the")) and demo.action.startswith("navigate"):
            assert demo.goal.split(" the ", 1)[1] in demo.instruction or "key" in demo.action
    teacher = lambda: ContextPlanner(PlannerConfig(p_random_action=0.0, p_hallucinate=0.0, p_distract=0.0, seed=3))  # noqa: E731
    observation = env.reset(2)
    args = (observation, env.episode_language_instruction, [], env.language_skill_set)
    response, goal = teacher().act_with_goal(*args)
    assert teacher().act(*args) == response and goal == demos[0].goal


def test_with_reasoning_the_label_states_the_goal_before_the_plan(toy_run):
    """``pretrain.reasoning``: the answer the agent learns is ``goal: <goal>. executable_plan: [<action>]``, in tokens
    of its own vocabulary (no unknown token), and decode_plan reads the action from it."""
    env = BabyAIEBEnv("spatial", split="val", resolution=56)
    demos = demonstrations(env, 0, policy="complete", rate=1.0, horizon=8, action_noise=0.0,
                           rng=np.random.default_rng(1))  # fmt: skip
    processor = AutoProcessor.from_pretrained(toy_run / AGENT_DIR)
    tokenizer = processor.tokenizer
    for demo in demos[:6]:
        plain = data.encode(processor, [demo], toy_config())
        reasoned = data.encode(processor, [demo], toy_config(reasoning=True))
        answer = reasoned["input_ids"][0, reasoned["labels"][0] != data.IGNORE]
        text = tokenizer.decode(answer, skip_special_tokens=True)
        assert text.startswith("goal :") and tokenizer.unk_token_id not in answer.tolist()
        assert decode_plan(text, demo.action_names) == [demo.action]
        assert (plain["labels"] != data.IGNORE).sum() < (reasoned["labels"] != data.IGNORE).sum()
    assert compact_answer("turn left") == "executable_plan: [turn left]"  # without a goal, as before


def test_the_sighting_is_the_latest_step_whose_view_shows_the_object_the_goal_needs_next():
    """``teacher.sighting``: the current step when the object is in view, else the latest context entry showing it
    (the one a memory line ``Step s:`` names); for a put while holding the object, the place's object; none while
    exploring."""
    from memctrl.agent.teacher import sighting
    from memctrl.envs.babyai.planner_policy import EXPLORE

    def shows(view, name):
        return any(o["name"] == name for o in view["objects"])

    kinds = set()
    for subset, index in (("long_horizon", 2), ("spatial", 0), ("complex_instruction", 1)):
        env = BabyAIEBEnv(subset, split="train", render=False)
        for demo in demonstrations(env, index, policy="complete", rate=1.0, horizon=4, action_noise=0.0,
                                   rng=np.random.default_rng(0)):  # fmt: skip
            if demo.goal == EXPLORE:
                assert demo.seen is None
                continue
            name = demo.goal.rsplit("the ", 1)[-1]
            if shows(demo.observation, name):
                assert demo.seen == demo.observation["env_step"]
                kinds.add("in view")
            else:
                showing = [entry.step for entry in demo.context if shows(entry.observation, name)]
                assert showing and demo.seen == max(showing) < demo.observation["env_step"]
                kinds.add("memory")
    assert kinds == {"in view", "memory"}
    view = {"env_step": 7, "objects": [{"name": "red ball"}]}
    assert sighting("put the red ball next to the blue box", view, []) is None  # the box is nowhere to be read
    assert sighting("pick up the red ball", view, []) == 7 and sighting(EXPLORE, view, []) is None


def test_with_sighting_the_label_says_where_the_goals_object_was_seen_in_the_shipped_vocabulary():
    """``pretrain.sighting``: ``goal: <goal>. seen at step <s>. executable_plan: [<action>]``, in tokens of the
    shipped agent's vocabulary (a warm restart keeps it), and both readers find what it says."""
    from memctrl.agent.shipped import SHIPPED_DIR
    from memctrl.backbones.compact_prompts import stated_goal, stated_sighting

    env = BabyAIEBEnv("long_horizon", split="val", resolution=56)
    demos = demonstrations(env, 0, policy="complete", rate=1.0, horizon=8, action_noise=0.0,
                           rng=np.random.default_rng(1))  # fmt: skip
    processor = AutoProcessor.from_pretrained(SHIPPED_DIR)
    tokenizer, cfg = processor.tokenizer, toy_config(reasoning=True, sighting=True)
    said = 0
    for demo in demos[:12]:
        batch = data.encode(processor, [demo], cfg)
        answer = batch["input_ids"][0, batch["labels"][0] != data.IGNORE]
        text = tokenizer.decode(answer, skip_special_tokens=True)
        assert tokenizer.unk_token_id not in answer.tolist()
        assert stated_goal(text) == demo.goal and stated_sighting(text) == demo.seen
        assert decode_plan(text, demo.action_names) == [demo.action]
        said += demo.seen is not None
    assert said > 0
    assert data.answer_text(demos[0], toy_config(reasoning=False, sighting=True)) == compact_answer(demos[0].action)


def test_an_agent_trained_with_reasoning_plays_through_hfbackbone(tmp_path):
    cfg = toy_config(steps=2, reasoning=True, max_new_tokens=24)
    trained = pretrain(cfg, tmp_path, seed=0, progress=False)
    assert json.loads((trained / SUMMARY).read_text())["reasoning"] is True
    backbone = HFBackbone(str(trained), **agent_backbone_kwargs(cfg))
    env, observation = episode("base")
    text = backbone.act(observation, env.episode_language_instruction, [], env.language_skill_set)
    assert isinstance(decode_plan(text, env.language_skill_set), list)  # two steps of training: any answer reads
