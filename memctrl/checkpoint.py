"""Crash-safe run state: atomic writes, per-stage checkpoints, and which stages are done.

Every file is written atomically (a temp file in the same directory, fsync, rename), so a run killed at any
instant leaves either the old or the new version, never half a file. Checkpoints are plain dicts of tensors and
numbers loaded with ``torch.load(..., weights_only=True)``: no pickle of arbitrary objects is ever read.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import torch

from memctrl.errors import MemCtrlError


class CheckpointError(MemCtrlError, RuntimeError):
    """A checkpoint that cannot be read: names the file and how to start its stage afresh."""


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """Write ``state`` (tensors, numbers, strings, nested dicts/lists of them) atomically."""
    import io

    buffer = io.BytesIO()
    torch.save(state, buffer)
    atomic_write_bytes(path, buffer.getvalue())


def load_checkpoint(path: Path, stage: str) -> dict[str, Any]:
    """Read a checkpoint written by ``save_checkpoint``; a corrupt or truncated one raises ``CheckpointError``."""
    try:
        return torch.load(path, weights_only=True)
    except Exception as err:  # torch raises several types for truncated or garbled zip archives
        raise CheckpointError(
            f"checkpoint {path} is corrupt or truncated ({type(err).__name__}: {err}). Nothing was changed. "
            f"To start the {stage!r} stage afresh, rerun with restart_stage={stage} "
            f"(it discards only that stage's checkpoint and outputs)"
        ) from err


# Files at least this big (model weights) are hashed once per process and remembered by their identity on disk
# (path, size, mtime, inode): a stage check over a 15 GB checkpoint then costs one read, not one per method.
# Smaller files are hashed every time, so a file rewritten within the clock's resolution is never missed.
MEMO_MIN_BYTES = 64 << 20
_memo: dict[tuple[str, int, int, int], str] = {}


def file_digest(path: Path) -> str | None:
    """The sha256 of a file's content (``None`` if it does not exist)."""
    import hashlib

    if not path.is_file():
        return None
    stat = path.stat()
    key = (str(path.resolve()), stat.st_size, stat.st_mtime_ns, stat.st_ino)
    if key in _memo:
        return _memo[key]
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    if stat.st_size >= MEMO_MIN_BYTES:
        _memo[key] = digest.hexdigest()
    return digest.hexdigest()
