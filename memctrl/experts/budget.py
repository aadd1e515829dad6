"""The request budget of ``expert.kind: openai`` (api.py): at most ``max_requests`` HTTP requests, counted by one
expert or, through a file under a lock, by every expert of a run and the run after a resume."""

from __future__ import annotations

import fcntl
import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from memctrl.errors import MemCtrlError


class RequestBudgetExceeded(MemCtrlError, RuntimeError):
    """The expert, or with a ``budget_path`` the whole run, used up its ``max_requests`` HTTP requests."""


class RequestBudget:
    """At most ``max_requests`` HTTP requests: this object's, or with ``path`` the whole run's.

    With a ``path`` the count is kept in that JSON file, ``{"requests_made": n, "max_requests": m}``, read and
    rewritten (written aside, then renamed) under an ``fcntl`` lock on ``<path>.lock`` for every request, so that
    the experts of every chunk and worker process of a run, and the run after a resume, spend one budget. The limit
    is always this object's ``max_requests``: a resumed run may raise it.
    """

    def __init__(self, max_requests: int, path: str | Path | None = None) -> None:
        self.max_requests = max_requests
        self.path = None if path is None else Path(path)
        self._made = 0  # the count when there is no file
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.used()  # a damaged count fails here, before any request

    def used(self) -> int:
        """The requests sent so far."""
        return self._made if self.path is None else self._read()

    def take(self) -> bool:
        """Counts one more request, or returns ``False`` (counting nothing) when none is left."""
        if self.path is None:
            if self._made >= self.max_requests:
                return False
            self._made += 1
            return True
        with self._locked():
            made = self._read()
            if made >= self.max_requests:
                return False
            tmp = self.path.with_name(self.path.name + ".tmp")
            tmp.write_text(
                json.dumps({"requests_made": made + 1, "max_requests": self.max_requests}), "utf-8"
            )
            tmp.replace(self.path)
            return True

    @contextmanager
    def _locked(self) -> Iterator[None]:
        # A lock file of its own: the count file is replaced on every write, and a lock on a replaced file
        # excludes no one.
        fd = os.open(self.path.with_name(self.path.name + ".lock"), os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            os.close(fd)  # releases the lock

    def _read(self) -> int:
        try:
            text = self.path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return 0
        try:
            made = json.loads(text)["requests_made"]
        except (ValueError, KeyError, TypeError):
            made = None
        if type(made) is not int or made < 0:
            raise MemCtrlError(
                f"{self.path} does not hold the run's request count: it reads {text[:100]!r}, not "
                f'{{"requests_made": <int >= 0>, "max_requests": <int>}}; restore it, or delete it to count from 0'
            )
        return made
