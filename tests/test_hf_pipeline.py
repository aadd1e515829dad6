"""The real-model path end to end on tiny random MLLMs: episodes through MemoryControlEnv and the toy recipe."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from memctrl.backbones.hf import HFBackbone
from memctrl.envs import MemoryControlEnv
from memctrl.envs.babyai import SUBSETS, BabyAIEBEnv
from memctrl.gates import make_gate
from memctrl.heads import MemoryHead
from memctrl.train import train
from tests.tiny_models import KINDS, tiny_model_dir

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("kind", KINDS)
def test_a_full_episode_of_every_subset_through_memory_control_env(kind):
    backbone = HFBackbone(str(tiny_model_dir(kind)), max_new_tokens=24, image_size=56)
    envs = [BabyAIEBEnv(eval_set=subset, resolution=56) for subset in SUBSETS]
    env = MemoryControlEnv(envs, backbone, horizon=2, episodes="sequential")
    rollout = env.rollout(31, policy=make_gate("complete"), break_when_any_done=False)
    done = rollout["next", "done"].squeeze(-1)  # (5, T)
    assert bool(done.any(dim=1).all()), (
        "every subset's episode ended (success, 30 steps or 10 invalid actions)"
    )
    first_end = done.float().argmax(dim=1)
    for row, end in enumerate(first_end.tolist()):
        assert (
            rollout["embedding"][row, : end + 1].abs().sum(-1).gt(0).all()
        )  # a real embedding at every step
    assert rollout["embedding"].shape[-1] == backbone.embedding_dim


def test_batched_and_unbatched_envs_take_the_same_decisions():
    backbone = HFBackbone(str(tiny_model_dir("qwen2_5_vl")), max_new_tokens=24, image_size=56)

    def play(batch: int) -> list[list[str]]:
        """The responses of each sub-episode over three steps (episode k plays eval episode k)."""
        env = MemoryControlEnv([BabyAIEBEnv("base", resolution=56) for _ in range(batch)], backbone, horizon=2,
                               episodes="sequential")  # fmt: skip
        td = env.reset()
        responses = []
        for _ in range(3):
            responses.append(list(env._responses))
            td["action"] = torch.ones(batch, 1)
            td = env.step(td)["next"]
        return [[step[k] for step in responses] for k in range(batch)]

    assert play(2)[0] == play(1)[0]


def test_toy_recipe_with_the_hf_backbone_runs_every_stage(tmp_path, monkeypatch):
    model = tiny_model_dir("qwen2_5_vl")
    # backbone=hf and the model are the only flags an HF run needs: the group sets everything else.
    overrides = [f"output_dir={tmp_path}", "backbone=hf", f"backbone.model={model}", "backbone.max_new_tokens=24",
                 "backbone.image_size=56", "env.resolution=56", "expert.episodes_per_subset=2",
                 "online.iterations=1", "online.episodes_per_batch=2", "env.num_envs=2", "eval.episodes=1",
                 "eval.num_envs=1", "eval.methods=[none,complete,simple,head_paper,head_rl,random_rl,novelty]",
                 "expert.labels=[paper]", "online.init=head_paper", "logger.backend="]  # fmt: skip
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        cfg = compose(config_name="toy", overrides=overrides)
    frozen = {k: v.clone() for k, v in HFBackbone(str(model)).model.state_dict().items()}
    built = []
    real_init = HFBackbone.__init__

    def recording_init(self, *args, **kwargs):
        real_init(self, *args, **kwargs)
        built.append(self)

    monkeypatch.setattr(HFBackbone, "__init__", recording_init)
    results = train(cfg)
    assert list(json.loads((tmp_path / "state.json").read_text())["stages"]) == ["expert", "offline", "online", "eval"]
    assert set(results["methods"]) == {"none", "complete", "simple", "head_paper", "head_rl", "random_rl",
                                       "novelty"}  # fmt: skip
    # The frozen agent left training exactly as it came: no weight of it moved.
    (backbone,) = built
    after = backbone.model.state_dict()
    assert all(torch.equal(after[k], v) for k, v in frozen.items())
    width = HFBackbone(str(model)).embedding_dim
    assert MemoryHead.from_pretrained(tmp_path / "heads" / "head_rl").embedding_dim == width
