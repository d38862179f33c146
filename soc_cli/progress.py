"""Progress on stderr: a bar on a terminal, sparse plain lines otherwise, nothing with --quiet.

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
    def __init__(self, owner: "Progress", name: str, total: int) -> None:
        self.owner, self.name, self.total = owner, name, max(int(total), 1)
        self.done = 0
        self.t0 = time.perf_counter()
        self._last_line = -1.0

    def update(self, done: int, info: str = "") -> None:
        self.done = min(int(done), self.total)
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
        elif frac >= 1.0 or elapsed - self._last_line >= self.owner.every_s or self._last_line < 0:
            out.write(f"{self.name}: {self.done}/{self.total} ({elapsed:.1f}s) {info}".rstrip() + "\n")
            out.flush()
            self._last_line = elapsed

    def close(self) -> None:
        if self.owner.enabled and self.owner.tty:
            self.owner.stream.write("\n")
            self.owner.stream.flush()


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
    callback : callable ``(task, done, total, info)`` or None
        Called on every update (also when ``enabled`` is False).
    """

    def __init__(self, enabled: bool = True, stream: TextIO | None = None, every_s: float = 10.0,
                 callback: Callable[[str, int, int, str], None] | None = None) -> None:
        self.enabled = enabled
        self.callback = callback
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.every_s = every_s

    def task(self, name: str, total: int) -> _Task | _NullTask:
        return _Task(self, name, total) if self.enabled or self.callback is not None else _NullTask()

    def note(self, text: str) -> None:
        if self.enabled:
            self.stream.write(text + "\n")
            self.stream.flush()


QUIET = Progress(enabled=False)
