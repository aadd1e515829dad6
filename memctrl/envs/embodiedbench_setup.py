"""Importing and building EmbodiedBench without its side effects, and the setup errors that name the fix.

Two things EmbodiedBench (commit ``b247936``) does to its host process, and how they are contained here:

* ``embodiedbench/main.py`` runs ``os.symlink(<package>/envs/eb_habitat/data, 'data')`` in the current directory
  when it is imported, and both env modules import it (for its logger). :func:`import_quietly` imports them from
  a fresh temporary directory, deleted afterwards, so a MemCtrl run leaves no ``data`` link behind.
* ``EBHabEnv.__init__`` calls ``GlobalHydra.instance().clear()`` (``habitat.get_config`` refuses to compose
  inside an initialized Hydra), and ``habitat.get_config`` registers habitat's search-path plugin and sets Hydra's
  version base for the rest of the process. :func:`preserved_hydra` puts all three back afterwards.

Habitat resolves its scene assets (``data/replica_cad``, ``data/objects/ycb``, ...) from the working directory,
which is why EmbodiedBench links ``data`` there. The README downloads them *inside* ``envs/eb_habitat``, so the
Habitat adapter runs every call into the simulator with that folder as the working directory
(:func:`working_directory`) instead of asking for a link in the user's.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from memctrl.errors import MemCtrlError

EB_COMMIT = "b247936"
EB_INSTALL_STEP = (
    f"clone https://github.com/EmbodiedBench/EmbodiedBench, check out commit {EB_COMMIT} and run "
    "`pip install -e . --no-deps` in it, inside this Python env"
)
# The modules EBAlfEnv imports beyond MemCtrl's own dependencies, pinned as EmbodiedBench's
# conda_envs/environment.yaml pins them (ai2thor, revtok, vocab, progressbar2 for `progressbar`, opencv for `cv2`).
ALFRED_INSTALL_STEP = (
    "`pip install ai2thor==2.1.0 revtok==0.0.3 vocab==0.0.5 progressbar2==4.5.0 opencv-python==4.10.0.84 "
    "gym==0.23.0 scipy` (the EB-ALFRED pins of EmbodiedBench's conda_envs/environment.yaml)"
)
# habitat-sim v0.3.0's conda packages are built for Python 3.9 only (its conda-build/matrix_builder.py), and
# MemCtrl's pinned torch / torchrl / tensordict need Python >= 3.10, so habitat-sim is built from source: its v0.3.0
# setup.py allows Python >= 3.9, `pip install .` builds headless with Bullet, and its requirements.txt pins
# numpy<1.24 (docs/embodiedbench.md says what was checked; the build itself was not run).
HABITAT_INSTALL_STEP = (
    "build habitat-sim v0.3.0 from source into this env (its aihabitat conda packages are Python 3.9 only): "
    "`git clone --branch v0.3.0 https://github.com/facebookresearch/habitat-sim && cd habitat-sim && "
    "pip install -r requirements.txt && pip install . -v` (headless with Bullet; needs cmake and the EGL dev "
    "libraries listed in its BUILD_FROM_SOURCE.md; its requirements.txt replaces this env's numpy with one "
    "below 1.24), then habitat-lab v0.3.0: `git clone -b v0.3.0 --depth 1 "
    "https://github.com/facebookresearch/habitat-lab && pip install -e habitat-lab/habitat-lab`"
)


class EmbodiedBenchSetupError(MemCtrlError, RuntimeError):
    """EmbodiedBench, its simulator, its display or its data is missing; the message names the setup step."""


class EmbodiedBenchSimulatorError(MemCtrlError, RuntimeError):
    """The simulator kept failing after every retry; the episodes already finished are kept."""


@contextlib.contextmanager
def working_directory(path: str | Path) -> Iterator[None]:
    """Run the block with ``path`` as the working directory, then return to the previous one."""
    previous = os.getcwd()
    os.chdir(path)
    try:
        yield
    finally:
        os.chdir(previous)


@contextlib.contextmanager
def preserved_hydra() -> Iterator[None]:
    """Put Hydra's process-wide state back after a block that changes it, as building ``EBHabEnv`` does.

    ``EBHabEnv.__init__`` clears ``GlobalHydra``, and its ``habitat.get_config`` (habitat-lab v0.3.x,
    ``habitat/config/default.py``) calls ``Plugins.instance().register(HabitatConfigPlugin)``, a search-path plugin
    that appends ``pkg://habitat/config/`` to the search path of every later compose, then composes inside
    ``initialize_config_dir(version_base=None)``, which sets Hydra's version base. The caller's ``GlobalHydra``,
    plugin registry and version base are restored. habitat needs its plugin only while ``get_config`` composes,
    and every ``EBHabEnv`` calls it again. The structured configs that habitat and EmbodiedBench put in Hydra's
    ``ConfigStore`` when imported stay: a later ``EBHabEnv`` composes with them (the modules are not imported
    twice), and they are all under the ``habitat/`` group, which MemCtrl's configs do not have.
    """
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.plugins import Plugins
    from hydra.version import VersionBase

    plugins = Plugins.instance()
    saved_hydra = GlobalHydra.instance().hydra
    saved_subclasses = {kind: list(classes) for kind, classes in plugins.plugin_type_to_subclass_list.items()}
    saved_classes = dict(plugins.class_name_to_class)
    saved_version_base = VersionBase.instance().getbase()
    try:
        yield
    finally:
        GlobalHydra.instance().clear()
        if saved_hydra is not None:
            GlobalHydra.instance().initialize(saved_hydra)
        # In place, so the registry keeps its own (defaultdict) objects.
        plugins.plugin_type_to_subclass_list.clear()
        plugins.plugin_type_to_subclass_list.update(saved_subclasses)
        plugins.class_name_to_class.clear()
        plugins.class_name_to_class.update(saved_classes)
        # Assigned, not setbase(): an unset version base is a sentinel that setbase() rejects.
        VersionBase.instance().version_base = saved_version_base


def import_quietly(module_name: str, simulator_step: str) -> Any:
    """Import an EmbodiedBench module from a throw-away working directory (its ``data`` link lands there).

    Raises:
        EmbodiedBenchSetupError: EmbodiedBench or one of its dependencies is not installed.
    """
    try:
        with tempfile.TemporaryDirectory(prefix="memctrl-eb-import-") as tmp, working_directory(tmp):
            return importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        if err.name is not None and err.name.split(".")[0] == "embodiedbench":
            raise EmbodiedBenchSetupError(
                f"EmbodiedBench is not installed (`import {module_name}` failed): {EB_INSTALL_STEP}; "
                f"then {simulator_step}"
            ) from err
        raise EmbodiedBenchSetupError(
            f"{module_name} needs the missing module {err.name!r}: {simulator_step}"
        ) from err


def check_alfred_setup(module: Any, x_tmp_dir: str) -> None:
    """An X server on EmbodiedBench's ``X_DISPLAY`` and the ALFRED trajectories, or the step that provides them."""
    display = module.X_DISPLAY
    socket, lock = Path(x_tmp_dir, ".X11-unix", f"X{display}"), Path(x_tmp_dir, f".X{display}-lock")
    if not socket.exists() and not lock.exists():
        raise EmbodiedBenchSetupError(
            f"EB-ALFRED needs an X server on display :{display} (neither {socket} nor {lock}): start one with "
            f"`Xvfb :{display} -screen 0 1024x768x24 &` or, with root and an NVIDIA driver, "
            f"`python -m embodiedbench.envs.eb_alfred.scripts.startx {display}` (EmbodiedBench README)"
        )
    data = Path(module.__file__).parent / "data" / "json_2.1.0"
    if not data.is_dir():
        # At b247936 the 1,267 trajectory files are committed to EmbodiedBench's git tree (not Git-LFS).
        raise EmbodiedBenchSetupError(
            f"EB-ALFRED trajectories are missing ({data}): at commit {EB_COMMIT} they are part of EmbodiedBench's "
            f"git tree, so install EmbodiedBench from a full clone: {EB_INSTALL_STEP}"
        )


def check_habitat_setup(module: Any, eval_set: str) -> Path:
    """The Habitat episodes and scene assets, or the step that provides them; returns the folder Habitat runs in."""
    package = Path(module.__file__).parent
    pickle = package / "datasets" / f"{eval_set}.pickle"
    if not pickle.is_file():
        raise EmbodiedBenchSetupError(
            f"EB-Habitat episodes are missing ({pickle}): run `git lfs pull` in EmbodiedBench"
        )
    with pickle.open("rb") as f:
        if f.read(24).startswith(b"version https://git-lfs"):
            raise EmbodiedBenchSetupError(
                f"{pickle} is a Git-LFS pointer, not the episodes: run `git lfs pull` in EmbodiedBench "
                "(EmbodiedBench issue #11)"
            )
    scenes = package / "data" / "replica_cad"
    if not scenes.is_dir():
        raise EmbodiedBenchSetupError(
            f"EB-Habitat scene assets are not at {scenes}: run `python -m habitat_sim.utils.datasets_download "
            f"--uids rearrange_task_assets` with {package} as the working directory (EmbodiedBench README)"
        )
    return package
