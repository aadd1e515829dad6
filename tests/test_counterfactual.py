"""Counterfactual labels: exact replays, branches that agree however they are made, the weighted BCE, and the
counterfactual stage and policy iteration through ``train(cfg)``."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict
from torch.nn.functional import binary_cross_entropy_with_logits

from collectors.counterfactual import (
    ACTION_KINDS,
    STEP_FLAGS,
    CounterfactualCollector,
    collect_counterfactual_episodes,
    delta_table,
    random_behaviour,
)
from collectors.expert import ExpertBuffer
from losses import MemoryBCELoss
from memctrl.config import validate_config
from memctrl.envs.babyai import BabyAIEBEnv
from memctrl.envs.babyai.planner import PlannerBackbone
from memctrl.errors import ConfigError
from memctrl.heads import MemoryHead, make_memory_actor
from memctrl.policy_iteration import delta_markdown
from memctrl.rundir import StaleStageError
from memctrl.stages import stage_config
from memctrl.train import train

ROOT = Path(__file__).resolve().parents[1]
REWARD = {"valid_offset": 1.0}  # the default config's reward
EPISODES = (0, 1, 2)  # long-horizon train episodes: long enough for many decisions, some of which matter


def collector(
    branch: str = "snapshot", stop_on_rejoin: bool = False, seed: int = 3
) -> CounterfactualCollector:
    env = BabyAIEBEnv(eval_set="long_horizon", split="train", render=False)
    backbone = PlannerBackbone(p_distract=0.06)
    return CounterfactualCollector(env, backbone, horizon=4, reward=REWARD, branch=branch,
                                   stop_on_rejoin=stop_on_rejoin, seed=seed)  # fmt: skip


def test_a_replay_reproduces_the_episode_exactly():
    c, gate = collector(), random_behaviour(0.4)
    for index in EPISODES:
        episode = c.play(index, gate)
        again = c.replay(episode, gate)
        assert [(s.action, s.keep, s.reward, s.valid, s.context_steps) for s in again.steps] == [
            (s.action, s.keep, s.reward, s.valid, s.context_steps) for s in episode.steps
        ]
        assert all(
            torch.equal(a.embedding, b.embedding) for a, b in zip(again.steps, episode.steps, strict=True)
        )
        assert again.success == episode.success and again.ret == episode.ret


def test_snapshot_and_replay_branches_give_the_same_delta_for_every_decision():
    gate = random_behaviour(0.4)
    ways = {(b, r): collector(b, r) for b in ("snapshot", "replay") for r in (False, True)}
    deltas = {way: [] for way in ways}
    for index in EPISODES:
        for way, c in ways.items():
            deltas[way] += c.deltas(c.play(index, gate), gate)
    reference = deltas[("snapshot", False)]
    assert all(d == reference for d in deltas.values())
    assert any(d != 0 for d in reference) and any(d == 0 for d in reference)  # the test has teeth
    # A replay steps the env through the prefix again but never calls the agent on it.
    assert ways[("replay", False)].agent_calls == ways[("snapshot", False)].agent_calls
    assert ways[("replay", False)].env_steps > ways[("snapshot", False)].env_steps
    # Stopping at the rejoin only ever saves steps.
    assert ways[("snapshot", True)].env_steps <= ways[("snapshot", False)].env_steps


def test_delta_is_keep_minus_discard():
    # Under a gate that never keeps, the factual run discards everywhere: Δ_t = G(branch) − G(factual).
    c, gate = collector(), random_behaviour(0.0)
    episode = c.play(0, gate)
    assert not any(s.keep for s in episode.steps)
    branch_returns = [c._run(episode, gate, flip=t) for t in range(len(episode.steps))]
    assert c.deltas(episode, gate) == [g - episode.ret for g in branch_returns]


def test_collected_samples_carry_delta_label_weight_and_kind():
    c, gate = collector(), random_behaviour(0.4)
    data, stats = collect_counterfactual_episodes(
        c, gate, num_episodes=2, seed=0, episode_offset=10, subset_id=4
    )
    delta = data["delta"]
    assert torch.equal(data["label_counterfactual"], (delta > 0).float())
    assert torch.equal(data["weight_counterfactual"], delta.abs())
    assert set(data["episode_id"].reshape(-1).tolist()) == {10, 11}
    assert data["subset_id"].unique().tolist() == [4]
    assert data["embedding_counterfactual"].shape == (len(data), 336)
    assert data["first"].sum() == 2  # one first step per episode
    assert stats["nonzero_delta"] == pytest.approx(float((delta != 0).float().mean()))
    assert stats["keep_rate"] == pytest.approx(float(data["keep"].mean()))


def test_delta_table_means_by_kind_of_step():
    flags = {flag: torch.zeros(4, 1) for flag in STEP_FLAGS}
    flags["first"][0] = 1.0
    flags["invalid"][2:] = 1.0
    data = TensorDict({"delta": torch.tensor([[2.0], [0.0], [-1.0], [1.0]]), **flags,
                       "action_kind": torch.tensor([[0], [0], [2], [ACTION_KINDS.index("other")]])},
                      batch_size=[4])  # fmt: skip
    rows = {row["kind"]: row for row in delta_table(data)}
    assert rows["all"]["mean_delta"] == 0.5 and rows["all"]["count"] == 4
    assert rows["first"]["mean_delta"] == 2.0 and rows["first"]["positive"] == 1.0
    assert rows["invalid"]["mean_delta"] == 0.0 and rows["invalid"]["negative"] == 0.5
    assert rows["action: navigate to"]["mean_delta"] == 1.0 and rows["action: put down"]["mean_delta"] == -1.0
    assert rows["action: open"]["count"] == 0 and rows["action: open"]["mean_delta"] is None  # not NaN
    json.loads(json.dumps(list(rows.values())), parse_constant=pytest.fail)  # strict JSON: no NaN anywhere
    assert "| action: open | 0 | – | – | – |" in delta_markdown(list(rows.values()))


def test_bce_sample_weights_scale_each_term():
    head = MemoryHead(4, hidden_dim=8)
    loss = MemoryBCELoss(make_memory_actor(head), class_weight="none", sample_weight=True)
    td = TensorDict(embedding=torch.randn(3, 4), label=torch.tensor([[1.0], [0.0], [1.0]]),
                    weight=torch.tensor([[2.0], [0.0], [0.5]]), batch_size=[3])  # fmt: skip
    logits = head(td["embedding"])
    expected = binary_cross_entropy_with_logits(logits, td["label"], weight=td["weight"])
    out = loss(td)
    torch.testing.assert_close(out["loss_bce"], expected)
    assert "weight" in loss.in_keys
    # A zero-weight sample gets no gradient: the loss does not change when its label flips.
    flipped = td.clone()
    flipped["label"][1] = 1.0
    torch.testing.assert_close(loss(flipped)["loss_bce"], out["loss_bce"])
    unweighted = MemoryBCELoss(make_memory_actor(head), class_weight="none")
    assert "weight" not in unweighted.in_keys


def test_buffer_draws_by_priority_and_exposes_the_weight(tmp_path):
    buffer = ExpertBuffer(
        tmp_path, capacity=6, batch_size=64, label_key="label_counterfactual", in_memory=True
    )
    weight = torch.tensor([[0.0], [3.0], [0.0], [1.0], [0.0], [0.0]])
    buffer.extend(TensorDict(embedding_counterfactual=torch.arange(6.0)[:, None], label_counterfactual=weight > 0,
                             weight_counterfactual=weight, batch_size=[6]))  # fmt: skip
    buffer.prioritize(weight.reshape(-1))
    batch = buffer.sample()
    assert set(batch["embedding"].reshape(-1).tolist()) <= {1.0, 3.0}  # zero priority: never drawn
    assert torch.equal(batch["weight"], weight[batch["embedding"].reshape(-1).long()])
    assert not (tmp_path / "texts.jsonl").exists()  # no text rows, no side file


def compose_toy(tmp_path: Path, *overrides: str):
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        return compose(config_name="toy", overrides=[f"output_dir={tmp_path}", *overrides])


# One subset, one branched episode per round: the smallest run that exercises both heads.
SMALL = ("subsets=[long_horizon]", "expert.episodes_per_subset=3", "counterfactual.episodes_per_subset=2",
         "counterfactual.zero_weight=0.1", "eval.episodes=2", "eval.num_envs=2", "logger.backend=")  # fmt: skip
PI = (
    "online.algorithm=counterfactual",
    "online.init=scratch",
    "counterfactual.rounds=2",
    "counterfactual.round_eval_episodes=1",
    "eval.methods=[none,head_counterfactual,random_counterfactual,head_cpi]",
)


@pytest.fixture(scope="module")
def pi_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("cpi")
    return out, train(compose_toy(out, *SMALL, *PI))


def test_counterfactual_stage_and_policy_iteration_through_train(pi_run):
    out, results = pi_run
    state = json.loads((out / "state.json").read_text())
    assert list(state["stages"]) == ["expert", "offline", "counterfactual", "online", "eval"]
    assert set(results["methods"]) == {"none", "head_counterfactual", "random_counterfactual", "head_cpi"}
    # head_counterfactual is round 0's head, which policy iteration reused; head_cpi is the last round's.
    heads = out / "heads"
    assert (heads / "head_counterfactual" / "model.safetensors").read_bytes() == (
        out / "counterfactual" / "round_0" / "head" / "model.safetensors").read_bytes()  # fmt: skip
    assert (heads / "head_cpi" / "model.safetensors").read_bytes() == (
        out / "counterfactual" / "cpi" / "round_1" / "head" / "model.safetensors").read_bytes()  # fmt: skip
    rounds = json.loads((out / "counterfactual" / "cpi" / "rounds.json").read_text())
    assert [r["round"] for r in rounds] == [0, 1]
    assert {"success", "keep_rate", "nonzero_delta", "val_success", "val_keep_rate"} <= set(rounds[0])
    assert (out / "counterfactual" / "cpi" / "rounds.png").stat().st_size > 0
    round0 = json.loads((out / "counterfactual" / "round_0" / "stats.json").read_text())
    assert rounds[0]["nonzero_delta"] == round0["nonzero_delta"]  # the same episodes, collected once
    assert "| all |" in (out / "counterfactual" / "round_0" / "delta_table.md").read_text()
    assert state["stages"]["online"]["inputs"]["counterfactual/round_0"]


def test_counterfactual_settings_stale_exactly_their_stages(pi_run):
    out, _ = pi_run

    def changed(override: str) -> tuple[str, ...]:
        key = override.split("=")[0]
        return (*(o for o in (*SMALL, *PI) if not o.startswith(key + "=")), override)

    with pytest.raises(StaleStageError, match="'counterfactual' stage.*zero_weight"):
        train(compose_toy(out, *changed("counterfactual.zero_weight=0.2")))
    with pytest.raises(StaleStageError, match="'online' stage.*counterfactual.rounds"):
        train(compose_toy(out, *changed("counterfactual.rounds=3")))
    cfg = compose_toy(out, *SMALL, *PI)
    assert "counterfactual.rounds" not in stage_config(cfg, "counterfactual")
    assert "counterfactual.rounds" in stage_config(cfg, "online") and "online.lr" not in stage_config(
        cfg, "online"
    )
    reinforce = compose_toy(out, *SMALL)
    assert "online.lr" in stage_config(reinforce, "online")
    assert "counterfactual.rounds" not in stage_config(reinforce, "online")


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (("online.algorithm=counterfactual", "online.init=scratch"), "set it > 0"),
        (
            ("online.algorithm=counterfactual", "counterfactual.episodes_per_subset=1"),
            "set online.init=scratch",
        ),
        (("eval.methods=[head_cpi]",), "set online.algorithm=counterfactual"),
        (("eval.methods=[head_counterfactual]",), "counterfactual.episodes_per_subset > 0"),
        (("counterfactual.episodes_per_subset=1", "counterfactual.branch=fork"), "counterfactual.branch"),
        (("online.algorithm=sarsa",), "online.algorithm"),
        (("stage=counterfactual",), "stage='counterfactual' is not valid"),
    ],
)
def test_invalid_counterfactual_settings_name_the_fix(tmp_path, overrides, message):
    with pytest.raises(ConfigError, match=message):
        validate_config(compose_toy(tmp_path, *overrides))


def test_a_run_recorded_before_online_algorithm_existed_is_still_reused(tmp_path):
    from memctrl.rundir import RunState

    cfg = compose_toy(tmp_path)
    state = RunState(tmp_path)
    state.mark_done("online", stage_config(cfg, "online"), {})
    del state.stages["online"]["config"]["online.algorithm"]  # as recorded before the key was added
    state.check_config({"online": stage_config(cfg, "online")})  # reinforce: what such a run did
    pi = compose_toy(tmp_path, *PI[:2], "counterfactual.episodes_per_subset=1")
    with pytest.raises(StaleStageError, match="online.algorithm: 'reinforce' -> 'counterfactual'"):
        state.check_config({"online": stage_config(pi, "online")})


def test_the_selection_script_refits_the_runs_own_round_0_head_exactly_and_scores_each_setting(pi_run):
    out, _ = pi_run
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import cf_selection

    rows, same = cf_selection.main(["--run", str(out), "--episodes", "1", "--fit-seeds", "2", "--settings", "4", "5"])
    assert same
    assert [label for label, _, _ in rows] == [
        "the run's: weighting=priority, zero_weight=0.1", "weighting=priority, zero_weight=1.0", "weighting=loss, zero_weight=0.03"]  # fmt: skip
    assert all(0.0 <= success <= 1.0 and 0.0 <= kept <= 1.0 for _, success, kept in rows)


def test_the_selection_script_refuses_a_run_whose_round_0_episodes_changed(pi_run, tmp_path):
    import shutil

    out, _ = pi_run
    copy = tmp_path / "run"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("run.lock"))
    damaged = next(p for p in sorted((copy / "counterfactual" / "round_0").rglob("*")) if p.is_file() and p.stat().st_size)
    damaged.write_bytes(damaged.read_bytes()[:-1])
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import cf_selection

    with pytest.raises(SystemExit, match="written by the finished 'counterfactual' stage"):
        cf_selection.main(["--run", str(copy), "--episodes", "1", "--settings", "4"])
