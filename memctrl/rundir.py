"""What a run directory guarantees: one writer at a time, and stages that know what produced them.

- ``run.lock`` is held with ``fcntl.flock`` for as long as a process writes the directory. A second process stops
  at once, naming the holder's PID. The kernel drops the lock when its holder dies, even by SIGKILL, so a lock
  left by a killed run never blocks the next one.
- Each finished stage records, in ``state.json``, the resolved config keys that affect it (:data:`STAGE_KEYS`) and
  the content hashes of the artifacts it read. On a rerun a finished stage whose keys and inputs are unchanged is
  reused; a changed key stops the run at start-up, naming the keys and the choices (``restart_stage=<stage>`` or
  a new ``output_dir``); changed inputs (an earlier stage was redone) rerun exactly that stage, and the log says so.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from memctrl.checkpoint import CheckpointError, atomic_write_text, file_digest
from memctrl.errors import MemCtrlError

LOCK_FILE = "run.lock"
STATE_FILE = "state.json"
# The config keys each stage's artifacts depend on ("-key" leaves a key of a block out). eval has none: each
# method's result is cached under its own key (memctrl.evaluate.cache_key). The online stage's keys are those of
# its online.algorithm (ONLINE_KEYS).
_COUNTERFACTUAL_KEYS = ("seed", "subsets", "backbone", "env", "-env.num_envs", "memory", "reward", "offline",
                        "counterfactual")  # fmt: skip
STAGE_KEYS: dict[str, tuple[str, ...]] = {
    "agent": ("seed", "pretrain"),
    "expert": ("seed", "subsets", "backbone", "env", "-env.num_envs", "expert", "memory.horizon",
               "checkpoint.expert_chunk"),
    "offline": ("seed", "offline", "expert.labels"),
    # round 0 only: the random gate's episodes and the head fitted on them
    "counterfactual": (*_COUNTERFACTUAL_KEYS, "-counterfactual.rounds", "-counterfactual.round_eval_episodes"),
    "online": ("seed", "subsets", "backbone", "env", "memory", "reward", "online", "offline.hidden_dim",
               "collector.num_workers", "collector.backend", "collector.sync"),
    "eval": (),
}  # fmt: skip
# Keys added after runs were recorded, with the value that does what those runs did: a finished stage recorded
# without one reads as having run with that value, so such a run directory is still reused.
ADDED_KEYS: dict[str, Any] = {"online.algorithm": "reinforce"}
ONLINE_KEYS: dict[str, tuple[str, ...]] = {
    "reinforce": STAGE_KEYS["online"],
    # counterfactual policy iteration: the counterfactual episodes and fits, for every round
    "counterfactual": (*_COUNTERFACTUAL_KEYS, "online.algorithm", "online.init"),
}


class RunLockedError(MemCtrlError, RuntimeError):
    """Another process holds the run directory's lock."""


class StaleStageError(MemCtrlError, RuntimeError):
    """A finished stage was produced with other settings than the ones asked for now."""


class RunLock:
    """An exclusive ``flock`` on ``<output_dir>/run.lock``, held until ``release`` (or the process's death)."""

    def __init__(self, output_dir: Path) -> None:
        self.path = output_dir / LOCK_FILE
        output_dir.mkdir(parents=True, exist_ok=True)
        self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(self._fd, 64, 0).decode(errors="replace").strip() or "unknown"
            os.close(self._fd)
            raise RunLockedError(
                f"{output_dir} is in use by another process (PID {holder}, lock {self.path}); wait for it to "
                f"finish or choose another output_dir"
            ) from None
        os.ftruncate(self._fd, 0)
        os.pwrite(self._fd, f"{os.getpid()}\n".encode(), 0)

    def release(self) -> None:
        if self._fd >= 0:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = -1

    def __enter__(self) -> RunLock:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.release()


def stage_config(cfg: DictConfig, stage: str) -> dict[str, Any]:
    """The resolved values of the keys ``stage`` depends on, flat (``"online.lr": 1e-4``)."""
    flat = flatten(OmegaConf.to_container(cfg, resolve=True))
    keys = ONLINE_KEYS[cfg.online.algorithm] if stage == "online" else STAGE_KEYS[stage]
    include = [k for k in keys if not k.startswith("-")]
    exclude = [k[1:] for k in keys if k.startswith("-")]
    return {key: value for key, value in flat.items()
            if any(is_under(key, k) for k in include) and not any(is_under(key, k) for k in exclude)}  # fmt: skip


def digest(path: Path) -> str | None:
    """Content hash of a file, or of every file under a directory (names included); ``None`` if absent."""
    if path.is_file():
        return file_digest(path)
    if not path.is_dir():
        return None
    h = hashlib.sha256()
    for file in sorted(p for p in path.rglob("*") if p.is_file()):
        h.update(str(file.relative_to(path)).encode())
        h.update((file_digest(file) or "").encode())
    return h.hexdigest()


class RunState:
    """``<output_dir>/state.json``: which stages are finished, with each one's config and input hashes."""

    def __init__(self, output_dir: Path) -> None:
        self.output_dir = output_dir
        self.path = output_dir / STATE_FILE
        self.stages: dict[str, dict[str, Any]] = {}
        if self.path.is_file():
            try:
                self.stages = json.loads(self.path.read_text())["stages"]
            except (json.JSONDecodeError, KeyError, TypeError) as err:
                raise CheckpointError(
                    f"{self.path} is corrupt or from an older version ({type(err).__name__}: {err}). Nothing was "
                    f"changed. Delete it to redo every stage, or choose a new output_dir"
                ) from err

    def is_done(self, stage: str) -> bool:
        return stage in self.stages

    def start(self, stage: str) -> None:
        """Note that ``stage`` is running (what a watcher of the run reads)."""
        self._write(running=stage)

    def check_config(self, cfg: DictConfig, stages: list[str]) -> None:
        """Stop (``StaleStageError``) if a finished stage among ``stages`` ran with other values of its keys."""
        for stage in stages:
            if stage not in self.stages:
                continue
            now = stage_config(cfg, stage)
            recorded = {**{k: v for k, v in ADDED_KEYS.items() if k in now}, **self.stages[stage]["config"]}
            differ = sorted(k for k in recorded.keys() | now.keys() if recorded.get(k) != now.get(k))
            if differ:
                changes = "; ".join(f"{k}: {recorded.get(k)!r} -> {now.get(k)!r}" for k in differ)
                raise StaleStageError(
                    f"the finished {stage!r} stage in {self.output_dir} ran with other settings ({changes}). "
                    f"Nothing was changed. To redo it with the new settings, rerun with restart_stage={stage}; "
                    f"to keep it, drop those overrides; or choose a new output_dir"
                )

    def inputs_changed(self, stage: str, inputs: dict[str, Path]) -> list[str]:
        """The inputs of a finished ``stage`` whose content differs from what it read."""
        recorded = self.stages[stage]["inputs"]
        return sorted(name for name, path in inputs.items() if recorded.get(name) != digest(path))

    def mark_done(self, stage: str, cfg: DictConfig, inputs: dict[str, Path]) -> None:
        self.stages[stage] = {"config": stage_config(cfg, stage),
                              "inputs": {name: digest(path) for name, path in inputs.items()}}  # fmt: skip
        self._write(running=None)

    def forget(self, stage: str) -> None:
        self.stages.pop(stage, None)
        self._write()

    def _write(self, running: str | None = None) -> None:
        state = {"stages": self.stages, "running": running}
        atomic_write_text(self.path, json.dumps(state, indent=1, default=str))


def is_under(key: str, prefix: str) -> bool:
    """Whether the flat key ``key`` is ``prefix`` or lies in the block ``prefix`` (``"online.lr"`` in ``"online"``)."""
    return key == prefix or key.startswith(prefix + ".")


def flatten(tree: Any, prefix: str = "") -> dict[str, Any]:
    """A resolved config container as flat dotted keys (``{"online": {"lr": 1e-4}}`` -> ``{"online.lr": 1e-4}``)."""
    if not isinstance(tree, dict):
        return {prefix: tree}
    out: dict[str, Any] = {}
    for name, value in tree.items():
        out.update(flatten(value, f"{prefix}.{name}" if prefix else name))
    return out
