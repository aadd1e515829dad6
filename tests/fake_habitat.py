"""The parts of habitat-lab v0.3.x that the EB-Habitat double (``tests/fake_embodiedbench.py``) stands on.

* ``get_config`` does what ``habitat.get_config`` (``habitat/config/default.py``) does to the process: it calls
  ``Plugins.instance().register(HabitatConfigPlugin)``, a ``SearchPathPlugin`` that appends habitat's config folder
  to the search path of every Hydra compose from then on, then composes the yaml inside
  ``initialize_config_dir(version_base=None, ...)``, which sets Hydra's version base. The yaml
  ``write_configs`` lays out needs that plugin: its defaults name ``/habitat: habitat_config_base``, found only in
  habitat's folder (habitat itself keeps that one in the ``ConfigStore``; its yaml under ``habitat/`` and
  ``benchmark/`` come through the plugin).
* ``EpisodeIterator`` orders episodes as habitat's does with its defaults (``shuffle=True``,
  ``group_by_scene=True``; EmbodiedBench's ``CustomEpisodeIterator`` keeps that): ``random.seed(seed)``,
  ``random.shuffle`` of the dataset's own list, then a stable grouping by scene.
* ``HabitatEnv`` is ``habitat.Env``'s episode API: the iterator, the ``current_episode`` setter, ``reset``.
"""

from __future__ import annotations

import os
import random
from pathlib import Path

from hydra import compose, initialize_config_dir
from hydra.core.config_search_path import ConfigSearchPath
from hydra.core.plugins import Plugins
from hydra.plugins.search_path_plugin import SearchPathPlugin
from omegaconf import DictConfig

HABITAT_SEED = 100  # habitat's `habitat.seed` default, which habitat.Env hands to the episode iterator
CONFIG_DIR = ""  # habitat's own config folder (pkg://habitat/config/ in habitat-lab); set by `write_configs`
EB_TASK_YAML = """# @package _global_
defaults:
  - /habitat: habitat_config_base
  - _self_

habitat:
  environment:
    max_episode_steps: 30
"""
HABITAT_BASE_YAML = f"seed: {HABITAT_SEED}\n"


class HabitatConfigPlugin(SearchPathPlugin):
    """``habitat.config.default_structured_configs.HabitatConfigPlugin``."""

    def manipulate_search_path(self, search_path: ConfigSearchPath) -> None:
        search_path.append(provider="habitat", path=f"file://{CONFIG_DIR}")


def get_config(config_path: str | Path) -> DictConfig:
    """``habitat.get_config(config_path)``: register the plugin, then compose the yaml in its own folder."""
    Plugins.instance().register(HabitatConfigPlugin)  # register_configs() -> register_hydra_plugin(...)
    config_path = Path(config_path)
    with initialize_config_dir(version_base=None, config_dir=str(config_path.parent)):
        return compose(config_name=config_path.name)


def write_configs(monkeypatch, habitat_dir: Path, task_yaml: Path) -> None:
    """Lay out habitat's config folder under ``habitat_dir`` and EmbodiedBench's task yaml at ``task_yaml``."""
    (habitat_dir / "habitat").mkdir(parents=True)
    (habitat_dir / "habitat" / "habitat_config_base.yaml").write_text(HABITAT_BASE_YAML)
    task_yaml.parent.mkdir(parents=True, exist_ok=True)
    task_yaml.write_text(EB_TASK_YAML)
    monkeypatch.setattr(f"{__name__}.CONFIG_DIR", os.fspath(habitat_dir))


class EpisodeIterator:
    """habitat's ``EpisodeIterator`` with habitat's default options: shuffle in place, then group by scene."""

    def __init__(self, episodes: list, seed: int) -> None:
        random.seed(seed)
        random.shuffle(episodes)  # the dataset's own list: EBHabEnv's dataset.episodes is shuffled too
        scenes: dict[str, int] = {}
        for episode in episodes:
            scenes.setdefault(episode.scene_id, len(scenes))
        self.episodes = sorted(episodes, key=lambda e: scenes[e.scene_id])
        self._iterator = iter(self.episodes)

    def __next__(self):
        return next(self._iterator)


class HabitatEnv:
    """``habitat.Env``'s episode API: ``episode_iterator``, the ``current_episode`` setter, ``reset``."""

    def __init__(self, episodes: list, seed: int) -> None:
        self.episode_iterator = EpisodeIterator(episodes, seed)
        self.current_episode = next(self.episode_iterator)  # habitat.Env loads its first episode here

    @property
    def current_episode(self):
        return self._current

    @current_episode.setter
    def current_episode(self, episode) -> None:
        self._current = episode
        self._from_iterator_on_reset = False  # habitat: `_episode_from_iter_on_reset = False`

    def reset(self):
        if self._from_iterator_on_reset:
            self._current = next(self.episode_iterator)
        self._from_iterator_on_reset = True
        return self._current
