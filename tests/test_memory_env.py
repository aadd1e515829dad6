from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from collectors.online import make_online_collector
from memctrl.envs.memory_env import MemoryControlEnv, paper_reward
from memctrl.gates import make_gate
from memctrl.heads import MemoryHead, make_memory_actor
from tests.fakes import CountingEnv, EchoBackbone


def _env(batch: int = 3, **kwargs) -> MemoryControlEnv:
    return MemoryControlEnv([CountingEnv() for _ in range(batch)], EchoBackbone(), horizon=2, **kwargs)


def test_passes_torchrl_check_env_specs():
    check_env_specs(_env(ask_agent_keep=True))


def test_description_text_is_carried_unless_turned_off():
    with_text = _env().rollout(3)
    texts = with_text["description"]  # (B, T) nested lists of str
    assert len(texts) == 3 and all(len(row) == 3 and all(isinstance(t, str) for t in row) for row in texts)
    env = _env(text_observation=False)
    check_env_specs(env)
    without = env.rollout(3)
    assert "description" not in without.keys() and "description" not in env.observation_spec.keys()
    torch.testing.assert_close(without["embedding"], with_text["embedding"])  # the same episodes otherwise


def test_paper_reward_is_success_plus_valid_with_weights():
    assert paper_reward(1.0, 1.0) == 2.0
    assert paper_reward(0.0, 1.0) == 1.0
    assert paper_reward(1.0, 0.0, success_weight=2.0, valid_weight=0.5) == 2.0
    assert (
        paper_reward(0.0, 0.0, valid_offset=1.0) == -1.0 and paper_reward(1.0, 1.0, valid_offset=1.0) == 1.0
    )


def test_memory_follows_the_gate_and_the_env_sees_the_context():
    env = _env(batch=1)
    td = env.reset()
    for keep in (1.0, 0.0, 1.0):
        td["action"] = torch.tensor([[keep]])
        td = env.step(td)["next"]
    bank = env.banks[0]
    assert [entry.step for entry in bank] == [0, 2]  # steps 0 and 2 kept, step 1 discarded
    assert env.envs[0].contexts == [[], [{"description": "start", "objects": [], "env_step": 0}],
                                    [{"description": "start", "objects": [], "env_step": 0}]]  # fmt: skip


def test_memory_rule_off_hands_the_env_no_context():
    env = _env(batch=1, memory_rule=False)
    td = env.reset()
    td["action"] = torch.ones(1, 1)
    env.step(td)
    assert env.envs[0].contexts == [None]


def test_invalid_plan_is_an_invalid_action_not_a_crash():
    env = MemoryControlEnv([CountingEnv()], EchoBackbone(invalid=True), horizon=None)
    td = env.reset()
    td["action"] = torch.ones(1, 1)
    out = env.step(td)["next"]
    assert out["action_valid"].item() == 0.0 and out["reward"].item() == 0.0  # R = r + 1[a valid] = 0 + 0


def test_partial_resets_restart_only_finished_sub_episodes():
    env = _env(batch=2, episodes="sequential")
    rollout = env.rollout(8, policy=make_gate("complete"), break_when_any_done=False)
    done = rollout["next", "done"].squeeze(-1)
    # sub-episode 0 plays episode 0 (3 steps) then 2 (5 steps); sub-episode 1 plays 1 (4 steps) then 3 (3 steps)
    assert done[0].nonzero().squeeze(-1).tolist() == [2, 7]
    assert done[1].nonzero().squeeze(-1).tolist() == [3, 6]
    assert rollout["episode_index"][0, :, 0].tolist() == [0, 0, 0, 2, 2, 2, 2, 2]


def test_play_from_starts_the_sequence_at_a_chosen_episode():
    env = _env(batch=2, episodes="sequential")
    env.play_from(2)
    assert env.reset()["episode_index"].reshape(-1).tolist() == [2, 3]
    with pytest.raises(ValueError, match="play_from needs episodes='sequential'"):
        _env(batch=1, episodes="random").play_from(0)


def test_one_batched_agent_call_per_step():
    env = _env(batch=3)
    env.reset()
    calls = env.backbone.calls
    env.rand_step(TensorDict(action=torch.ones(3, 1), batch_size=[3]))
    assert env.backbone.calls == calls + 1


def test_collector_yields_complete_episodes():
    env = _env(batch=3)
    collector = make_online_collector(
        env, make_memory_actor(MemoryHead(8, hidden_dim=4)), episodes_per_batch=5
    )
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    done = batch["next", "done"].squeeze(-1)
    traj = batch["collector", "traj_ids"]
    assert int(done.sum()) == 5 and bool(done[-1])
    for t in traj.unique():  # every trajectory ends exactly once, at its last step
        steps = (traj == t).nonzero().squeeze(-1)
        assert done[steps].tolist() == [False] * (len(steps) - 1) + [True]


def test_gates_read_the_observation():
    td = TensorDict(embedding=torch.zeros(4, 8), max_similarity=torch.tensor([[-1.0], [0.5], [0.95], [1.0]]),
                    agent_keep=torch.tensor([[1.0], [0.0], [1.0], [0.0]]), batch_size=[4])  # fmt: skip
    assert make_gate("none")(td.clone())["action"].sum() == 0
    assert make_gate("complete")(td.clone())["action"].sum() == 4
    assert make_gate("simple")(td.clone())["action"].squeeze(-1).tolist() == [1.0, 0.0, 1.0, 0.0]
    novelty = make_gate("novelty", novelty_threshold=0.9)(td.clone())["action"].squeeze(-1)
    assert novelty.tolist() == [1.0, 1.0, 0.0, 0.0]
    big = TensorDict(embedding=torch.zeros(4000, 8), batch_size=[4000])
    assert abs(make_gate("random", keep_rate=0.3)(big)["action"].mean().item() - 0.3) < 0.03


def test_max_similarity_is_the_cosine_to_the_closest_kept_entry():
    env = _env()
    rollout = env.rollout(3, policy=make_gate("complete"))  # the first episode lasts 3 steps
    # EchoBackbone embeds step t as the constant vector t: step 0 is zero (cosine 0), later steps are parallel.
    sims = rollout["max_similarity"][0, :, 0].tolist()
    assert sims[0] == -1.0 and sims[1] == 0.0 and sims[2] == pytest.approx(1.0)
    nothing = env.rollout(3, policy=make_gate("none"))
    assert (nothing["max_similarity"] == -1.0).all()


def test_grouped_sub_episodes_replay_each_episode_with_a_shared_group_id():
    env = _env(batch=4, group_size=2, seed=3)
    rollout = env.rollout(12, policy=make_gate("complete"), break_when_any_done=False)
    index, group = rollout["episode_index"][..., 0], rollout["episode_group"][..., 0]  # (B, T)
    starts = torch.ones_like(rollout["next", "done"][..., 0])
    starts[:, 1:] = rollout["next", "done"][:, :-1, 0]  # a step that follows an end starts an episode

    def episodes(k):  # (index, group) of each episode sub-episode k started, in order
        return [(int(index[k, t]), int(group[k, t])) for t in range(12) if starts[k, t]]

    for first, second in ((0, 1), (2, 3)):  # a block's members play the same episodes, under the same ids
        n = min(len(episodes(first)), len(episodes(second)))
        assert n >= 2 and episodes(first)[:n] == episodes(second)[:n]
    ids_a = {g for _, g in episodes(0) + episodes(1)}
    ids_b = {g for _, g in episodes(2) + episodes(3)}
    assert not ids_a & ids_b  # the two blocks' episodes never share an id
    check_env_specs(_env(batch=4, group_size=2))
    assert "episode_group" not in _env(batch=4).reset().keys()  # ungrouped envs do not pay for the column
    other = _env(batch=4, group_size=2, seed=4).rollout(3, policy=make_gate("complete"))
    assert not set(other["episode_group"].reshape(-1).tolist()) & (ids_a | ids_b)  # nor do envs seeded apart
    with pytest.raises(ValueError, match="group_size must be a positive int that divides the 3 sub-episodes"):
        _env(batch=3, group_size=2)


def test_collected_groups_feed_the_leave_one_out_baseline():
    from losses import MemoryReinforceLoss

    actor = make_memory_actor(MemoryHead(8, hidden_dim=4))
    collector = make_online_collector(_env(batch=4, group_size=2), actor, episodes_per_batch=8)
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    done = batch["next", "done"].squeeze(-1)
    firsts = torch.cat([torch.tensor([0]), done.nonzero().squeeze(-1)[:-1] + 1])
    groups = batch["episode_group"].squeeze(-1)[firsts]
    assert groups.unique().numel() < groups.numel()  # some episodes were played twice in this batch
    # CountingEnv's rewards ignore the memory, so rollouts of one episode earn the same returns: against each
    # other their advantage is 0 and μ gets no gradient, while the batch-mean baseline credits episode length.
    for baseline, moved in (("loo", False), ("mean", True)):
        actor.zero_grad()
        loss = MemoryReinforceLoss(actor, baseline=baseline, gamma=0.9, normalize_advantage=False)
        loss(batch.clone())["loss_actor"].backward()
        assert any(p.grad.abs().sum() > 0 for p in actor.parameters()) == moved, baseline
