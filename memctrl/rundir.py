"""What a run directory guarantees: one writer at a time, and stages that know what produced them.

- ``run.lock`` is held with ``fcntl.flock`` for as long as a process writes the directory. A second process stops
  at once, naming the holder's PID. The kernel drops the lock when its holder dies, even by SIGKILL, so a lock
  left by a killed run never blocks the next one.
- Each finished stage records, in ``state.json``, the resolved config keys that affect it (its entry in
  ``memctrl.stages.STAGES``), the content hashes of the artifacts it read, and the size and sha256 of every file
  it wrote; any later run checks those files before it reads or deletes anything, and a damaged one stops it
  with one line naming the file and the ``restart_stage`` that remakes it. An unfinished stage records the
  settings it started with, and a resumed one is checked against them exactly as a finished one is. On a rerun a finished stage whose keys and inputs are unchanged is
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
# Keys added after runs were recorded, with the value that does what those runs did: a finished stage recorded
# without one reads as having run with that value, so such a run directory is still reused.
# (EmbodiedBench runs recorded before env.train_on_eval trained on the eval episodes: theirs reads as true.)
ADDED_KEYS: dict[str, Any] = {
    "online.algorithm": "reinforce",
    "env.loop": "memctrl",
    "env.train_on_eval": True,
}


class RunDir:
    """Every path under a run's ``output_dir``: the one place that spells them.

    Layout (README, "What a run writes"): ``config.yaml``, ``state.json``, ``run.lock``, ``agent/`` and
    ``pretrain/`` (an own-agent run), ``expert/`` (``chunks/``, ``buffer/``, ``texts.jsonl``, ``stats.json``,
    ``cache/``), ``checkpoints/<head>.pt``, ``heads/<head>/``, ``counterfactual/``, ``eval/<tag>/`` (each method's
    cached summary, and its EmbodiedBench-format episodes under ``running/``), ``results.{json,md}``, ``sweep.png``, ``logs/``,
    ``plots/`` and ``evaluate[_<split>]/`` (``memctrl.evaluate``'s report).
    """

    def __init__(self, root: Path | str) -> None:
        self.root = Path(root)

    def __truediv__(self, relative: str) -> Path:
        return self.root / relative

    def relative(self, path: Path) -> str:
        return path.relative_to(self.root).as_posix()

    @property
    def config(self) -> Path:
        return self.root / "config.yaml"

    @property
    def agent(self) -> Path:
        return self.root / "agent"

    @property
    def pretrain(self) -> Path:
        return self.root / "pretrain"

    @property
    def expert(self) -> Path:
        return self.root / "expert"

    @property
    def expert_chunks(self) -> Path:
        return self.expert / "chunks"

    @property
    def expert_cache(self) -> Path:
        return self.expert / "cache"

    @property
    def expert_requests(self) -> Path:
        """An API expert's HTTP requests so far: one budget per run, kept across resumes and restarts."""
        return self.expert / "requests.json"

    def expert_chunk(self, subset_index: int, chunk: int) -> Path:
        return self.expert_chunks / f"{subset_index:02d}_{chunk:04d}.pt"

    def head(self, name: str) -> Path:
        return self.root / "heads" / name

    def checkpoint(self, name: str) -> Path:
        return self.root / "checkpoints" / f"{name}.pt"

    @property
    def counterfactual(self) -> Path:
        return self.root / "counterfactual"

    @property
    def policy_iteration(self) -> Path:
        """Counterfactual policy iteration's rounds after the first (the online stage's)."""
        return self.counterfactual / "cpi"

    def counterfactual_round(self, r: int) -> Path:
        """Round 0 (the counterfactual stage's, reused by policy iteration) or a later round of policy iteration."""
        return self.counterfactual / "round_0" if r == 0 else self.policy_iteration / f"round_{r}"

    def eval_cache(self, tag: str) -> Path:
        return self.root / "eval" / tag

    def eb_results(self, tag: str, env: str, model: str, method: str) -> Path:
        """A method's EmbodiedBench-format results, ``eval/<tag>/running/<env>/<model>_<method>``: EmbodiedBench's
        own ``running/eb_<env>/<model>_<exp_name>`` layout, whose ``<eval_set>/results/`` its summarizer reads
        (``evaluator/summarize_result.py`` names each file by what follows ``running/`` in its path)."""
        return self.eval_cache(tag) / "running" / env / f"{model}_{method}"

    @property
    def logs(self) -> Path:
        return self.root / "logs"

    @property
    def plots(self) -> Path:
        return self.root / "plots"

    def report(self, split: str) -> Path:
        """``memctrl.evaluate``'s report directory for ``split``."""
        return self.root / ("evaluate" if split == "eval" else f"evaluate_{split}")

    @property
    def results(self) -> Path:
        return self.root / "results.json"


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


def config_values(cfg: DictConfig, keys: tuple[str, ...]) -> dict[str, Any]:
    """The resolved values of ``keys`` in ``cfg``, flat (``"online.lr": 1e-4``); ``"-key"`` leaves a key of an
    included block out."""
    flat = flatten(OmegaConf.to_container(cfg, resolve=True))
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


def local_model_dir(backbone: DictConfig) -> Path | None:
    """The local checkpoint directory an ``hf`` backbone loads (``None`` for a hub id or another kind): what a
    stage or a cached evaluation records by content (:func:`digest`), since a path says nothing of what is in it."""
    model = backbone.get("model")
    if backbone.get("kind") == "hf" and model and Path(model).is_dir():
        return Path(model)
    return None


def artifact_records(run: RunDir, paths: list[Path]) -> dict[str, dict[str, Any]]:
    """``{relative path: {"size": bytes, "sha256": hex}}`` of every file at or under ``paths`` (absent ones skipped);
    temporary files (``.*.tmp``) left out."""
    files: list[Path] = []
    for path in paths:
        if path.is_file():
            files.append(path)
        elif path.is_dir():
            files += sorted(p for p in path.rglob("*") if p.is_file() and not p.name.endswith(".tmp"))
    return {run.relative(f): {"size": f.stat().st_size, "sha256": file_digest(f)} for f in files}


def differences(recorded: dict[str, Any], now: dict[str, Any], added: dict[str, Any] | None = None) -> str:
    """``"key: recorded -> now; ..."`` for every flat key whose value differs ("" when none does). A key of
    ``added`` (default :data:`ADDED_KEYS`) that ``now`` holds and ``recorded`` lacks reads as its value there."""
    added = ADDED_KEYS if added is None else added
    recorded = {**{k: v for k, v in added.items() if k in now}, **recorded}
    differ = sorted(k for k in recorded.keys() | now.keys() if recorded.get(k) != now.get(k))
    return "; ".join(f"{k}: {recorded.get(k)!r} -> {now.get(k)!r}" for k in differ)


class ArtifactError(CheckpointError):
    """A file a finished stage wrote is missing or differs from what the stage recorded."""


class RunState:
    """``<output_dir>/state.json``: which stages are finished, each with the config it ran with, the hashes of the
    artifacts it read and the size and hash of every file it wrote; and the config each unfinished stage started
    with, so that a resumed stage is checked as strictly as a finished one."""

    def __init__(self, output_dir: Path) -> None:
        self.run = RunDir(output_dir)
        self.output_dir = self.run.root
        self.path = output_dir / STATE_FILE
        self.stages: dict[str, dict[str, Any]] = {}
        self.started: dict[str, dict[str, Any]] = {}
        if self.path.is_file():
            try:
                state = json.loads(self.path.read_text())
                self.stages, self.started = state["stages"], dict(state.get("started") or {})
            except (json.JSONDecodeError, KeyError, TypeError, UnicodeDecodeError) as err:
                raise CheckpointError(
                    f"{self.path} is corrupt or from an older version ({type(err).__name__}: {err}). Nothing was "
                    f"changed. Delete it to redo every stage, or choose a new output_dir"
                ) from err

    def is_done(self, stage: str) -> bool:
        return stage in self.stages

    def start(self, stage: str, config: dict[str, Any]) -> None:
        """Note that ``stage`` is running, with ``config`` (its keys' values), unless it already started."""
        self.started.setdefault(stage, config)
        self._write(running=stage)

    def check_config(self, configs: dict[str, dict[str, Any]], *, restart: list[str] = ()) -> None:
        """Stop (``StaleStageError``) if a stage in ``configs`` (name -> the values of its keys now) finished, or
        started and did not finish, with other values; ``restart``: the stages the request restarts already (the
        message names them with the stale one)."""
        for stage, now in configs.items():
            if stage in self.stages:
                changes, what = differences(self.stages[stage]["config"], now), "finished"
            elif stage in self.started:
                changes, what = differences(self.started[stage], now), "unfinished"
            else:
                continue
            if changes:
                redo = "redo it" if what == "finished" else "start it afresh"
                names = f"[{','.join([*restart, stage])}]" if restart else stage
                raise StaleStageError(
                    f"the {what} {stage!r} stage in {self.output_dir} ran with other settings ({changes}). "
                    f"Nothing was changed. To {redo} with the new settings, rerun with restart_stage={names}; "
                    f"to keep it, drop those overrides; or choose a new output_dir"
                )

    def verify(self, stage: str) -> None:
        """Stop (``ArtifactError``) if a file the finished ``stage`` recorded is missing or changed."""
        for relative, record in self.stages.get(stage, {}).get("artifacts", {}).items():
            path = self.run / relative
            problem = None
            if not path.is_file():
                problem = "is missing"
            elif (size := path.stat().st_size) != record["size"]:
                problem = f"has {size} bytes, {record['size']} when the stage wrote it"
            elif file_digest(path) != record["sha256"]:
                problem = "has changed since the stage wrote it (its sha256 differs)"
            if problem:
                raise ArtifactError(
                    f"{path}, written by the finished {stage!r} stage, {problem}. Nothing was changed. Rerun with "
                    f"restart_stage={stage} to remake it, or choose a new output_dir"
                )

    def inputs_changed(self, stage: str, inputs: dict[str, Path]) -> list[str]:
        """The inputs of a finished ``stage`` whose content differs from what it read."""
        recorded = self.stages[stage]["inputs"]
        return sorted(name for name, path in inputs.items() if recorded.get(name) != digest(path))

    def mark_done(
        self, stage: str, config: dict[str, Any], inputs: dict[str, Path], artifacts: list[Path] = ()
    ) -> None:
        self.stages[stage] = {"config": config,
                              "inputs": {name: digest(path) for name, path in inputs.items()},
                              "artifacts": artifact_records(self.run, list(artifacts))}  # fmt: skip
        self.started.pop(stage, None)
        self._write(running=None)

    def forget(self, stage: str) -> None:
        self.stages.pop(stage, None)
        self.started.pop(stage, None)
        self._write()

    def _write(self, running: str | None = None) -> None:
        state = {"stages": self.stages, "started": self.started, "running": running}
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
