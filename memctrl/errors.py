"""The errors a user can fix: each message says what was wrong and what would be right.

The entry points print a ``MemCtrlError``, a Ctrl-C and a full disk as one line and exit with status 2, with no
traceback (``HYDRA_FULL_ERROR=1`` shows one); any other exception is a bug and keeps its traceback.
"""

from __future__ import annotations

import errno
import os
import sys
from collections.abc import Callable
from typing import Any


class MemCtrlError(Exception):
    """Base class of the errors a user can fix."""


class ConfigError(MemCtrlError, ValueError):
    """A config value that is unknown, impossible or inconsistent with another."""


class MissingDependencyError(MemCtrlError, ImportError):
    """An optional package (EmbodiedBench, openai, ray, a logger) that the chosen setting needs."""


def run_cli(main: Callable[[Any], Any], cfg: Any) -> Any:
    """``main(cfg)``, printing a ``MemCtrlError`` as one clear line and exiting with status 2.

    torchrl's INFO lines (one per storage it initializes) are lowered to DEBUG's level: shown only with
    ``hydra.verbose=torchrl``.
    """
    import logging

    torchrl_log = logging.getLogger("torchrl")
    if torchrl_log.level < logging.WARNING and not torchrl_log.isEnabledFor(logging.DEBUG):
        torchrl_log.setLevel(logging.WARNING)
    resume = f"rerun the same command to resume the run in {cfg.output_dir}" if "output_dir" in cfg else (
        "rerun the same command")  # fmt: skip
    try:
        return main(cfg)
    except MemCtrlError as err:
        _exit(f"error: {err}")
    except KeyboardInterrupt:
        _exit(f"interrupted: every finished step is saved; {resume}")
    except OSError as err:
        if err.errno != errno.ENOSPC:
            raise
        where = f" while writing {err.filename}" if err.filename else ""
        _exit(f"error: no space left on the device{where}. Nothing saved was lost: free some space, then {resume}")


def _exit(line: str) -> None:
    if os.environ.get("HYDRA_FULL_ERROR") == "1":
        raise
    print(line, file=sys.stderr)
    sys.exit(2)
