"""Every YAML in configs/ composes, each config group's file holds every key its kind reads, and bad values fail
at start-up naming the valid choices."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from memctrl.config import validate_config
from memctrl.errors import ConfigError

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
PRIMARY = sorted(p.stem for p in CONFIGS.glob("*.yaml") if p.stem != "pretrain_agent")
# The EB recipes (configs/eb_*.yaml, picked with --config-name like every recipe) compose configs/recipes/_*.yaml
RECIPES = sorted(p.stem for p in CONFIGS.glob("eb_*.yaml"))
BACKBONES = sorted(p.stem for p in (CONFIGS / "backbone").glob("*.yaml"))


def _compose(name: str = "default", overrides: list[str] | None = None):
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        return compose(config_name=name, overrides=overrides or [])


@pytest.mark.parametrize("name", PRIMARY)
def test_every_primary_config_composes_and_validates(name):
    validate_config(_compose(name))


@pytest.mark.parametrize("recipe", RECIPES)
def test_every_recipe_composes_and_its_compute_note_matches_what_it_composes(recipe):
    cfg = _compose(recipe)
    assert cfg.backbone.kind == "hf" and cfg.backbone.model and cfg.env.kind.startswith("eb_")
    validate_config(cfg)
    note = (CONFIGS / f"{recipe}.yaml").read_text()
    iterations, episodes = map(int, re.search(r"(\d+) iterations x (\d+) episodes", note).groups())
    assert (iterations, episodes) == (cfg.online.iterations, cfg.online.episodes_per_batch)


@pytest.mark.parametrize("backbone", [b for b in BACKBONES if b != "planner"])
def test_every_hf_backbone_choice_holds_exactly_the_keys_hfbackbone_reads(backbone):
    from memctrl.backbones.hf_options import HF_KEYS

    cfg = _compose("default", [f"backbone={backbone}", "backbone.model=DIR"])
    assert set(cfg.backbone) == {"kind", *HF_KEYS}
    assert "p_distract" not in cfg.backbone  # no planner keys in an HF run


@pytest.mark.parametrize("model", [b for b in BACKBONES if b not in ("hf", "planner")])
def test_every_model_file_starts_from_hf_yaml_and_sets_only_what_differs(model):
    from omegaconf import OmegaConf

    hf = OmegaConf.load(CONFIGS / "backbone" / "hf.yaml")
    own = OmegaConf.load(CONFIGS / "backbone" / f"{model}.yaml")
    assert list(own.pop("defaults")) == ["hf", "_self_"]
    assert set(own) <= set(hf) and all(own[key] != hf[key] for key in own), OmegaConf.to_yaml(own)


def test_hf_yaml_sets_every_option_to_hfbackbones_own_default():
    """One set of defaults: ``HFBackbone(model)`` in Python is ``backbone=hf backbone.model=...`` on the command line."""
    import dataclasses

    from omegaconf import OmegaConf

    from memctrl.backbones.hf_options import HFOptions

    hf = OmegaConf.to_container(OmegaConf.load(CONFIGS / "backbone" / "hf.yaml"))
    defaults = {f.name: f.default for f in dataclasses.fields(HFOptions) if f.name != "model"}
    assert {key: hf[key] for key in defaults} == defaults


def test_hf_options_are_the_hfbackbone_constructor_and_from_config_keys(tmp_path):
    from memctrl.backbones.hf import HFBackbone
    from memctrl.backbones.hf_options import HF_KEYS, HFOptions

    assert HF_KEYS[0] == "model" and HFOptions(model="DIR").prompt == "full"
    with pytest.raises(ValueError, match=r"unknown backbone keys \['pooled'\] for kind 'hf'; valid: \['attn_"):
        HFBackbone.from_config({"kind": "hf", "model": "DIR", "pooled": "mean"})
    with pytest.raises(ValueError, match=r"pooling 'max' is not supported; valid: \('last', 'mean'\)"):
        HFBackbone(str(tmp_path), pooling="max")  # checked before anything loads


def test_the_hf_backbone_needs_no_other_flag():
    validate_config(_compose("default", ["backbone=hf", "backbone.model=DIR"]))


def test_the_planner_group_holds_exactly_the_keys_the_planner_reads():
    import inspect

    from memctrl.envs.babyai.planner import PlannerBackbone

    cfg = _compose("default")
    assert set(cfg.backbone) - {"kind"} == set(inspect.signature(PlannerBackbone).parameters)


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("stage=pretrain", "stage='pretrain' is not valid; choose one of \\['all', 'expert'"),
        ("backbone.kind=gpt", "backbone.kind='gpt' is not valid; choose one of \\['planner', 'hf'\\]"),
        ("env.kind=alfred", "env.kind='alfred' is not valid; choose one of \\['babyai_eb', 'eb_alfred', 'eb_habitat'\\]"),
        ("expert.labels=[mixed]", "expert.labels\\[...\\]='mixed' is not valid; choose one of \\['paper', 'hindsight'\\]"),
        ("expert.labels=hindsight", "must be a non-empty list of label rules, e.g. 'expert.labels=\\[hindsight\\]'"),
        ("logger.backend=mlflow", "logger.backend='mlflow' is not valid"),
        ("eval.methods=[none,rag]", "unknown method 'rag'; valid methods: \\['none'"),
        ("eval.methods=[none,random_rl]", "'random_rl', which copies the keep rate of 'head_rl': add 'head_rl'"),
        ("subsets=[base,visual_appearance]", "subsets has 'visual_appearance', which env=babyai_eb does not have"),
        ("memory.horizon=0", "a horizon must be a positive int or null"),
        ("expert.p_random=1.5", "expert.p_random must lie in \\[0, 1\\]"),
        ("backbone=hf", "backbone=hf needs backbone.model"),
        ("eval.episodes=51", "eval.episodes=51: each BabyAI-EB eval split holds 50 episodes; .*\\[1, 50\\]"),
        ("online.init=warm", "online.init='warm' is not valid; choose one of \\['scratch', 'head_paper', 'head_hindsight'\\]"),
        ("expert.labels=[paper] online.init=head_hindsight eval.methods=[none]", "online.init='head_hindsight' is not valid"),
        ("expert.labels=[paper] online.init=head_paper eval.methods=[none,head_hindsight]",
         "'head_hindsight', trained on hindsight labels, which expert.labels=\\['paper'\\] does not"),  # a written list is strict
        ("online.group_size=3 env.num_envs=8", "online.group_size=3 must be a positive int dividing env.num_envs=8"),
        ("online.group_size=4 env.num_envs=8", "gives 2 groups of envs, fewer than the 5 subsets"),
        ("online.baseline=loo online.group_size=1", "set online.group_size >= 2"),
        ("eval.split=test", "eval.split='test' is not valid; choose one of \\['eval', 'val'\\]"),
        ("env=eb_alfred", "backbone=planner reads BabyAI-EB's symbols"),
        ("env=eb_alfred backbone=hf backbone.model=DIR", "expert=oracle is BabyAI-EB's"),
        ("env=eb_alfred backbone=hf backbone.model=DIR expert=openai expert.labels=[paper,hindsight]", "expert.labels has hindsight, which needs"),
        ("--config-name=eb_alfred_qwen2_5_vl_7b eval.split=val", "eval.split='val' is not valid; choose one of \\['eval'\\]"),
        ("--config-name=eb_alfred_qwen2_5_vl_7b eval.methods=[none,rule]", "method 'rule' reads which objects"),
        ("expert=hf", "expert=hf needs expert.backbone.model"),
    ],
)  # fmt: skip
def test_bad_values_fail_naming_the_valid_choices(override, message):
    words = override.split()
    name = words.pop(0).removeprefix("--config-name=") if words[0].startswith("--config-name=") else "default"
    with pytest.raises(ConfigError, match=message):
        validate_config(_compose(name, words))


def test_eval_methods_auto_follows_the_labels_and_the_stages():
    from memctrl.config import eval_methods

    default = eval_methods(_compose("default", []))
    assert default == ["none", "complete", "simple", "head_paper", "head_rl", "random_paper", "random_rl", "novelty",
                       "head_hindsight", "random_hindsight", "rule", "random1_paper", "random1_hindsight", "random1_rl"]
    hindsight = eval_methods(_compose("toy", ["expert.labels=[hindsight]"]))
    assert "head_hindsight" in hindsight and not {"head_paper", "random_paper", "random1_paper"} & set(hindsight)
    counterfactual = eval_methods(_compose("default", ["counterfactual.episodes_per_subset=2"]))
    assert {"head_counterfactual", "random1_counterfactual"} <= set(counterfactual)
    eb = eval_methods(_compose("default", ["env=eb_alfred", "backbone=hf", "backbone.model=DIR", "expert=openai",
                                           "expert.labels=[paper]", "online.init=head_paper"]))  # fmt: skip
    assert "rule" not in eb and "head_hindsight" not in eb
