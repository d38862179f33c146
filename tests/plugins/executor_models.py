"""Plugin models for tests/test_executors.py and the executor measurements (``model.factory:
"tests.plugins.executor_models:..."``): a slow simulator, one that fails inside the Monte Carlo,
one that kills the worker process running it (always, or once).

All are :class:`tests.plugins.linear.LinearChain` underneath, with ``step`` and ``observe``
computed row by row (a BLAS product over the batch, ``x @ A.T``, can give a row other bits in a
batch of another size): their rollouts have the same bits wherever, and in whatever company,
they run — what bit-identical executors need of a model.
"""

import multiprocessing
import os
import time

from tests.plugins.linear import LinearChain


def _burn(seconds: float) -> None:
    """Keep a core busy for ``seconds`` (real work for the scheduler, unlike a sleep)."""
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


class RowwiseChain(LinearChain):
    """LinearChain whose every row is computed on its own (batch-invariant bits)."""

    def step(self, x, u, k):
        return (x[:, None, :] * self.A).sum(axis=2) + (u[:, None, :] * self.B).sum(axis=2)

    def observe(self, x):
        return (x[:, None, :] * self.C).sum(axis=2)


class SlowChain(RowwiseChain):
    """A slow simulator in miniature: every ``step`` call costs ``call_seconds`` plus
    ``row_seconds`` per row (a finite-element code steps its rollouts one after the other)."""

    def __init__(self, row_seconds: float = 0.01, call_seconds: float = 0.0, **params):
        super().__init__(**params)
        self.row_seconds, self.call_seconds = row_seconds, call_seconds

    def step(self, x, u, k):
        _burn(self.call_seconds + self.row_seconds * x.shape[0])
        return super().step(x, u, k)


class RaisesInMonteCarlo(RowwiseChain):
    """Raises at ``k = at`` in step calls of at least ``min_rows`` rows: the Monte Carlo's batches
    (in-process) and chunks (on a worker); the optimizer's and the experiments' calls are smaller."""

    def __init__(self, at: int = 3, min_rows: int = 50, **params):
        super().__init__(**params)
        self.at, self.min_rows = at, min_rows

    def step(self, x, u, k):
        if k == self.at and x.shape[0] >= self.min_rows:
            raise RuntimeError(f"the solver diverged at step {k}")
        return super().step(x, u, k)


class KillsWorker(RowwiseChain):
    """In a worker process (one with a parent), a step call of at least ``min_rows`` rows kills
    the process (``os._exit``). With a ``marker`` file, only once: the file is created first and
    the task's retry succeeds. In the main process it is a plain RowwiseChain."""

    def __init__(self, marker: str | None = None, min_rows: int = 50, **params):
        super().__init__(**params)
        self.marker, self.min_rows = marker, min_rows

    def step(self, x, u, k):
        if multiprocessing.parent_process() is not None and x.shape[0] >= self.min_rows:
            if self.marker is None:
                os._exit(1)
            if not os.path.exists(self.marker):
                open(self.marker, "w").close()
                os._exit(1)
        return super().step(x, u, k)


def slow(**params):
    return SlowChain(**params)


def raises_in_monte_carlo(**params):
    return RaisesInMonteCarlo(**params)


def kills_worker_once(marker: str, **params):
    return KillsWorker(marker=marker, **params)


def kills_worker(**params):
    return KillsWorker(marker=None, **params)
