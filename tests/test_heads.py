from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from memctrl.checkpoint import CheckpointError
from memctrl.heads import MemoryHead, make_memory_actor


def test_three_linear_layers_to_one_logit():
    head = MemoryHead(16, hidden_dim=8)
    linears = [m for m in head.modules() if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(16, 8), (8, 8), (8, 1)]


def test_save_and_load_round_trip(tmp_path):
    head = MemoryHead(16, hidden_dim=8)
    head.save_pretrained(tmp_path / "h")
    assert sorted(p.name for p in (tmp_path / "h").iterdir()) == ["config.json", "model.safetensors"]
    loaded = MemoryHead.from_pretrained(tmp_path / "h")
    x = torch.randn(4, 16)
    torch.testing.assert_close(loaded(x), head(x))


def test_loading_a_directory_without_a_head_names_the_missing_files(tmp_path):
    with pytest.raises(CheckpointError, match="model.safetensors"):
        MemoryHead.from_pretrained(tmp_path)


def test_attaching_to_another_embedding_size_fails_clearly():
    with pytest.raises(ValueError, match="expects 16-dim embeddings but the backbone gives 32-dim"):
        MemoryHead(16).check_backbone(32)


def test_actor_samples_in_training_and_thresholds_in_evaluation():
    head = MemoryHead(4, hidden_dim=4)
    torch.nn.init.zeros_(head.net[-1].weight)
    torch.nn.init.constant_(head.net[-1].bias, 0.3)  # p = sigmoid(0.3) ≈ 0.57 everywhere
    actor = make_memory_actor(head)
    td = TensorDict(embedding=torch.randn(2000, 4), batch_size=[2000])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert actor(td.clone())["action"].mean() == 1.0  # p >= 0.5 -> keep
    with set_exploration_type(ExplorationType.RANDOM):
        rate = actor(td.clone())["action"].mean().item()
    assert 0.52 < rate < 0.63
    assert isinstance(actor.get_dist(td), torch.distributions.Bernoulli)
