"""Progress on stderr: a bar on a terminal, sparse plain lines otherwise, nothing with --quiet.

Off a terminal (a log, a CI job, a pipe) a task writes its first update, then a line every
``every_s`` seconds, and its last update when it closes; a task of few, slow steps (the
optimizer's iterations: ``task(..., each=True)``) writes a line per update, at most one per
``min_s`` seconds, so a log shows every iteration's cost as it comes.

From Python, pass ``Progress()`` to a stage for the same output, or
``Progress(callback=fn)`` to receive every update as ``fn(task, done, total, info)`` (for a
notebook widget, a log, a tqdm bar); ``Progress(enabled=False, callback=fn)`` keeps stderr quiet.
"""

from __future__ import annotations

import sys
import time
from typing import Callable, TextIO

__all__ = ["Progress", "QUIET"]


class _Task:
    def __init__(self, owner: "Progress", name: str, total: int, each: bool = False) -> None:
        self.owner, self.name, self.total = owner, name, max(int(total), 1)
        self.each = each
        self.done = 0
        self.info = ""
        self.t0 = time.perf_counter()
        self._last_line = -1.0
        self._pending = False    # an update not written yet (off a terminal)

    def update(self, done: int, info: str = "") -> None:
        self.done = min(int(done), self.total)
        self.info = info
        if self.owner.callback is not None:
            self.owner.callback(self.name, self.done, self.total, info)
        if not self.owner.enabled:
            return
        out = self.owner.stream
        frac = self.done / self.total
        elapsed = time.perf_counter() - self.t0
        if self.owner.tty:
            width = 28
            fill = int(round(width * frac))
            bar = "#" * fill + "-" * (width - fill)
            out.write(f"\r{self.name:<10} [{bar}] {self.done}/{self.total} {elapsed:6.1f}s {info}"[:120].ljust(120))
            out.flush()
        else:
            since = elapsed - self._last_line
            if (frac >= 1.0 or self._last_line < 0 or since >= self.owner.every_s
                    or (self.each and since >= self.owner.min_s)):
                self._line(elapsed)
            else:
                self._pending = True

    def _line(self, elapsed: float) -> None:
        out = self.owner.stream
        out.write(f"{self.name}: {self.done}/{self.total} ({elapsed:.1f}s) {self.info}".rstrip() + "\n")
        out.flush()
        self._last_line = elapsed
        self._pending = False

    def close(self) -> None:
        if not self.owner.enabled:
            return
        if self.owner.tty:
            self.owner.stream.write("\n")
            self.owner.stream.flush()
        elif self._pending:      # the last update, held back by the rate limit
            self._line(time.perf_counter() - self.t0)


class _NullTask:
    def update(self, done: int, info: str = "") -> None:
        pass

    def close(self) -> None:
        pass


class Progress:
    """Progress reporter.

    Parameters
    ----------
    enabled : bool
        False for --quiet.
    stream : text stream (stderr by default)
    every_s : float
        Minimum seconds between plain lines when the stream is not a terminal.
    min_s : float
        The same for a task of few, slow steps (``task(..., each=True)``): a line per update,
        at most one per ``min_s`` seconds.
    callback : callable ``(task, done, total, info)`` or None
        Called on every update (also when ``enabled`` is False).
    """

    def __init__(self, enabled: bool = True, stream: TextIO | None = None, every_s: float = 10.0,
                 callback: Callable[[str, int, int, str], None] | None = None, min_s: float = 1.0) -> None:
        self.enabled = enabled
        self.callback = callback
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.every_s = every_s
        self.min_s = min_s

    def task(self, name: str, total: int, each: bool = False) -> _Task | _NullTask:
        """A task of ``total`` steps; ``each``: a plain line per update (rate-limited by ``min_s``)."""
        return _Task(self, name, total, each) if self.enabled or self.callback is not None else _NullTask()

    def note(self, text: str) -> None:
        if self.enabled:
            self.stream.write(text + "\n")
            self.stream.flush()


QUIET = Progress(enabled=False)
