"""Every YAML in configs/ composes, and bad values fail at start-up naming the valid choices."""

from __future__ import annotations

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from memctrl.factories import validate_config

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
PRIMARY = sorted(p.stem for p in CONFIGS.glob("*.yaml"))
RECIPES = sorted(p.stem for p in (CONFIGS / "recipes").glob("*.yaml"))


def _compose(name: str = "default", overrides: list[str] | None = None):
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        return compose(config_name=name, overrides=overrides or [])


@pytest.mark.parametrize("name", PRIMARY)
def test_every_primary_config_composes_and_validates(name):
    validate_config(_compose(name))


@pytest.mark.parametrize("recipe", RECIPES)
def test_every_recipe_composes_over_the_default(recipe):
    cfg = _compose("default", [f"+recipes={recipe}"])
    assert cfg.backbone.kind == "hf" and cfg.backbone.model
    validate_config(cfg)


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("stage=pretrain", "stage='pretrain' is not valid; choose one of \\['all', 'expert'"),
        ("backbone.kind=gpt", "backbone.kind='gpt' is not valid; choose one of \\['planner', 'hf'\\]"),
        (
            "env.kind=alfred",
            "env.kind='alfred' is not valid; choose one of \\['babyai_eb', 'eb_alfred', 'eb_habitat'\\]",
        ),
        (
            "expert.labels=mixed",
            "expert.labels='mixed' is not valid; choose one of \\['paper', 'hindsight'\\]",
        ),
        ("logger.backend=mlflow", "logger.backend='mlflow' is not valid"),
        ("eval.methods=[none,rag]", "eval.methods\\[...\\]='rag' is not valid"),
        ("subsets=[base,visual_appearance]", "subsets\\[...\\]='visual_appearance' is not valid"),
        ("memory.horizon=0", "a horizon must be a positive int or null"),
        ("expert.p_random=1.5", "expert.p_random must lie in \\[0, 1\\]"),
        ("backbone.kind=hf", "backbone.kind=hf needs backbone.model"),
        ("eval.episodes=51", "eval.episodes=51: each BabyAI-EB eval split holds 50 episodes; .*\\[1, 50\\]"),
        ("online.init=warm", "online.init='warm' is not valid; choose one of \\['scratch', 'offline'"),
        ("online.init=hindsight offline.compare_labels=false", "online.init=hindsight starts from the head"),
        (
            "online.group_size=3 env.num_envs=8",
            "online.group_size=3 must be a positive int dividing env.num_envs=8",
        ),
        ("online.group_size=4 env.num_envs=8", "gives 2 groups of envs, fewer than the 5 subsets"),
        ("online.baseline=loo online.group_size=1", "set online.group_size >= 2"),
        ("eval.split=test", "eval.split='test' is not valid; choose one of \\['eval', 'val'\\]"),
        ("env.kind=eb_alfred eval.split=val", "eval.split='val' is not valid; choose one of \\['eval'\\]"),
    ],
)
def test_bad_values_fail_naming_the_valid_choices(override, message):
    with pytest.raises(ValueError, match=message):
        validate_config(_compose("default", override.split()))
