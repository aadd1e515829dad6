"""Both loss modules work unchanged inside torchrl's ``Trainer``."""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.trainers import Trainer

from collectors.online import make_online_collector
from losses import MemoryBCELoss, MemoryReinforceLoss
from memctrl.envs.memory_env import MemoryControlEnv
from memctrl.heads import MemoryHead, make_memory_actor
from tests.fakes import CountingEnv, EchoBackbone


def _trainer(loss_module, collector) -> Trainer:
    return Trainer(
        collector=collector, total_frames=60, frame_skip=1, optim_steps_per_batch=1, loss_module=loss_module,
        optimizer=torch.optim.Adam(loss_module.parameters(), lr=1e-2), logger=None, progress_bar=False,
    )  # fmt: skip


def _collector(head):
    env = MemoryControlEnv([CountingEnv() for _ in range(2)], EchoBackbone(), horizon=2)
    return make_online_collector(env, make_memory_actor(head), episodes_per_batch=4)


def test_reinforce_loss_in_torchrl_trainer_moves_the_head():
    head = MemoryHead(8, hidden_dim=8)
    before = [p.detach().clone() for p in head.parameters()]
    _trainer(MemoryReinforceLoss(make_memory_actor(head)), _collector(head)).train()
    assert all(not torch.equal(b, p) for b, p in zip(before, head.parameters(), strict=True))


def test_bce_loss_in_torchrl_trainer_learns_the_labels():
    torch.manual_seed(0)
    head = MemoryHead(8, hidden_dim=16)
    loss_module = MemoryBCELoss(make_memory_actor(head))
    x = torch.randn(256, 8)
    labelled = TensorDict(embedding=x, label=(x[:, :1] > 0).float(), batch_size=[256])
    trainer = _trainer(loss_module, _collector(head))
    trainer.optim_steps_per_batch = 40
    trainer.register_op("process_optim_batch", lambda batch: labelled.clone())  # the expert buffer's role
    trainer.train()
    assert loss_module(labelled)["accuracy"].item() > 0.9
