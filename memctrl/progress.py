"""One progress display per stage: the stage's name and its work done out of the total.

A stage makes one :class:`StageProgress` with its whole total (every episode of every subset, method and horizon)
and hands its ``update`` down as a callback; collectors and loops import nothing from here, they only call
``on_episode()``. On a terminal it is a tqdm bar; elsewhere (a log file, CI) it prints a plain line to stderr at
every tenth of the total and at the end, so a log holds about ten lines per stage and no carriage returns.
"""

from __future__ import annotations

import sys
import time
from typing import Any, TextIO

from tqdm import tqdm


class StageProgress:
    """Work done in stage ``name``: ``initial`` of ``total`` ``unit`` at the start (what a resumed run reuses).

    ``enabled=False`` shows nothing. ``stream`` (default stderr) decides the form: a tqdm bar when it is a
    terminal, plain lines ``[name] done/total unit (p%), elapsed`` otherwise.
    """

    def __init__(
        self,
        name: str,
        total: int,
        *,
        unit: str = "episodes",
        initial: int = 0,
        enabled: bool = True,
        stream: TextIO | None = None,
    ) -> None:
        self.name, self.total, self.unit, self.done = name, max(0, int(total)), unit, min(int(initial), int(total))
        self.enabled = enabled and self.total > 0
        self.stream = stream if stream is not None else sys.stderr
        self._start = time.perf_counter()
        self._bar: Any = None
        self._next_line = 0  # the tenth of the total whose plain line is printed next
        if self.enabled and _is_terminal(self.stream):
            self._bar = tqdm(total=self.total, initial=self.done, desc=name, unit=f" {unit}", file=self.stream,
                             dynamic_ncols=True)  # fmt: skip
        elif self.enabled:
            self._next_line = 10 * self.done // self.total + 1
            if self.done:
                self._line(f"resumed at {self.done}/{self.total} {unit}")

    def update(self, n: int = 1, note: str | None = None) -> None:
        """``n`` more units done; ``note`` (e.g. the loss) is shown beside the count."""
        self.done = min(self.total, self.done + n)
        if self._bar is not None:
            self._bar.update(n)
            if note:
                self._bar.set_postfix_str(note, refresh=False)
        elif self.enabled and 10 * self.done >= self._next_line * self.total:
            self._next_line = 10 * self.done // self.total + 1
            tail = f", {note}" if note else ""
            self._line(f"{self.done}/{self.total} {self.unit} ({100 * self.done // self.total}%), {self._elapsed()}{tail}")

    def tick(self) -> None:
        """One unit done (the ``on_episode`` callback collectors call)."""
        self.update(1)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self) -> StageProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _elapsed(self) -> str:
        seconds = int(time.perf_counter() - self._start)
        return f"{seconds // 60}m{seconds % 60:02d}s"

    def _line(self, text: str) -> None:
        print(f"[{self.name}] {text}", file=self.stream, flush=True)


def _is_terminal(stream: TextIO) -> bool:
    isatty = getattr(stream, "isatty", None)
    return bool(isatty and isatty())
