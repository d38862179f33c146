"""Compiled kernels over several threads: the built-in models' steps, the Monte Carlo's sweep.

A compiled step (:mod:`soc_cli.models.tridiag`'s kernels, heat1d's sweep, heat2d's and heat3d's
Douglas ADI) is serial and releases the GIL (``nogil``). :func:`over_ranges` cuts a batch of
``B`` rollouts into contiguous ranges of rows and runs the kernel on each range in its own
thread, every thread writing its rows of one output array: no copy, no extra state-sized memory
(each thread has its own small workspace). A rollout's arithmetic does not depend on the rows it
is stepped with, so the bits are those of one call whatever the threads (tested).

How many: ``SOC_MODEL_THREADS`` = ``auto`` (default: the cores this process may run on) or a
positive integer, read at the first split; :func:`use_threads` sets it for a block of code. It is
not a model parameter and changes no config hash. An executor's worker processes step on one
thread each (the executor's workers are the parallelism there), set by the executor.

The same helper threads run the stages' state-sized passes split by states (:func:`over_ranges` by
states): evaluate's statistics sweep and block sums, the EnKF's member anomalies and member
update (BLAS products cut on multiples of 64 states, ``align``, so that BLAS's register tiles
fall where they fall in one product), the Gauss-Newton state residuals, CheckedModel's
finiteness check, the task's state term by runs; each split keeps every number's operations in
order (tested on one and three threads).

When: a call is split only where each thread gets at least :data:`MIN_UPDATES` state updates
(about 1 ms of kernel time at ~100 M updates/s), so a small model's many small steps stay on one
thread, where the hand-off would cost more than it saves. A single rollout is never split.

Measured 2026-12-20 with bench/run.py's ``heat2d.step_threads`` (``make bench-huge``) on a
2-core VM: heat2d at n = 1000 (10^6 states), 20 rollouts, outputs recycled (buffers.py): 11.5 ms
per rollout-step on one thread, 5.8 ms on two. The kernels are memory-bound at that size.

Why threads and not numba's ``prange``: numba's default (workqueue) threading layer aborts the
process when two Python threads enter parallel code at once (numba issues 8563, 9288), and the
stages call the model from a second thread (optimize's overlapped normal equations). Plain
Python threads over serial ``nogil`` kernels have no such layer.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Iterator

from ..errors import ConfigError

__all__ = ["MIN_UPDATES", "READ_UPDATES", "COPY_UPDATES", "PRODUCT_UPDATES", "thread_count", "use_threads", "set_threads", "over_ranges", "in_parts", "parts_for", "ranges",
           "helper_cpu_seconds"]

_ENV = "SOC_MODEL_THREADS"
_PREFIX = "soc-model"
MIN_UPDATES = 1 << 17          # state updates per thread below which a step is not split
# Handing a part to a helper thread cost ~0.1 ms on the 2-core VM of the benches (a trivial
# in_parts of two parts: 104 us; the sleeping helper's core is woken through the hypervisor),
# so a pass of a few hundred microseconds gains nothing from it. Measured there 2026-12-21
# (docs/scale.md), one thread against two:
# jit.all_finite 0.17 / 0.42 ms at 1.2 M elements, 3.3 / 4.0 ms at 10^7 and 15.4 / 14.9 ms at
# 5 x 10^7 (one core's reads already take the memory bandwidth); the EnKF's member update
# 0.26 / 0.58 ms at 10^4 states (20 members, 9 outputs), 3.7 / 3.5 ms at 10^5 and 59 / 48 ms
# at 10^6; jit.copy_finite 0.12 / 0.17 ms at 5 x 10^5 elements and 0.49 / 0.39 ms at 1.2 x 10^6.
READ_UPDATES = 1 << 24         # per thread, for a pass that only reads (jit.all_finite)
COPY_UPDATES = 1 << 19         # per thread, for a copy (jit.copy_finite)
PRODUCT_UPDATES = 1 << 23      # per thread, for the EnKF's BLAS products by states (multiply-adds)

_count: int | None = None      # resolved from the environment at the first split
_pool: tuple[int, int, ThreadPoolExecutor] | None = None   # (pid, helpers, pool)
_lock = threading.Lock()
_helper_cpu = 0.0              # CPU seconds the helper threads spent in kernels (helper_cpu_seconds)


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _resolve(value: str | None) -> int:
    text = (value or "auto").strip().lower()
    if text == "auto":
        return _cores()
    try:
        count = int(text)
    except ValueError:
        count = 0
    if count < 1:
        raise ConfigError(f"{_ENV}={value!r}: expected auto or a positive integer (threads per model step)")
    return count


def thread_count() -> int:
    """The threads a large step is split over in this process."""
    global _count
    if _count is None:
        _count = _resolve(os.environ.get(_ENV))
    return _count


def set_threads(count: int | str) -> None:
    """Set the thread count for the rest of the process (``"auto"`` or a positive integer)."""
    global _count
    _count = _resolve(str(count))


@contextlib.contextmanager
def use_threads(count: int | str) -> Iterator[int]:
    """Split large steps over ``count`` threads inside the ``with`` block (tests, benchmarks)."""
    global _count
    previous, _count = _count, _resolve(str(count))
    try:
        yield _count
    finally:
        _count = previous


def helper_cpu_seconds() -> float:
    """CPU seconds the helper threads have spent in kernels so far in this process (the calling
    thread's share is its own ``time.thread_time``)."""
    return _helper_cpu


def _helpers(count: int) -> ThreadPoolExecutor:
    """The pool of ``count`` helper threads (made again after a fork: a child has no threads)."""
    global _pool
    with _lock:
        if _pool is None or _pool[0] != os.getpid() or _pool[1] < count:
            if _pool is not None and _pool[0] == os.getpid():
                _pool[2].shutdown(wait=False)
            _pool = (os.getpid(), count, ThreadPoolExecutor(max_workers=count, thread_name_prefix=_PREFIX))
        return _pool[2]


def _timed(call: Callable[[int], None], i: int) -> None:
    global _helper_cpu
    c0 = time.thread_time()
    try:
        call(i)
    finally:
        spent = time.thread_time() - c0
        with _lock:
            _helper_cpu += spent


def parts_for(rows: int, updates_per_row: int, minimum: int | None = None) -> int:
    """How many threads a pass over ``rows`` rows of ``updates_per_row`` updates each is split
    over: at most :func:`thread_count` and ``rows``, each with ``minimum`` updates (default
    :data:`MIN_UPDATES`)."""
    least = MIN_UPDATES if minimum is None else minimum
    return max(1, min(thread_count(), rows, rows * updates_per_row // least))


def in_parts(call: Callable[[int], None], parts: int) -> None:
    """``call(i)`` for ``i in range(parts)``, part 0 on this thread and the others on helper
    threads. ``call`` must write only its own part's outputs. Every part is waited for before an
    error is raised (the lowest part's)."""
    if parts <= 1:
        call(0)
        return
    if threading.current_thread().name.startswith(_PREFIX):   # nested in a helper: never wait on the pool
        for i in range(parts):
            call(i)
        return
    pool = _helpers(parts - 1)
    futures = [pool.submit(_timed, call, i) for i in range(1, parts)]
    errors: list[BaseException | None] = [None] * parts
    try:
        call(0)
    except BaseException as err:  # noqa: BLE001 - re-raised once every thread is done
        errors[0] = err
    for i, future in enumerate(futures, start=1):   # the outputs are written in place: wait for all
        try:
            future.result()
        except BaseException as err:  # noqa: BLE001
            errors[i] = err
    for err in errors:
        if err is not None:
            raise err


def ranges(total: int, parts: int, align: int = 1) -> list[tuple[int, int]]:
    """``parts`` contiguous ranges covering ``range(total)``, their sizes within one (``align``:
    every inner bound a multiple of it, the sizes within ``align``; fewer ranges where some
    would be empty)."""
    size, extra = divmod(total, parts)
    bounds = [0]
    for i in range(parts):
        bounds.append(bounds[-1] + size + (1 if i < extra else 0))
    if align > 1:
        inner = {b - b % align for b in bounds[1:-1]} - {0}
        bounds = [0, *sorted(inner), total]
    return list(zip(bounds[:-1], bounds[1:]))


def over_ranges(call: Callable[[int, int], None], count: int, updates_per_item: int, align: int = 1,
                minimum: int | None = None) -> None:
    """``call(lo, hi)`` for contiguous ranges ``[lo, hi)`` covering ``range(count)`` (a model's
    rollouts, or the states of a pass split by states), on up to :func:`thread_count` threads
    (this one included) when each gets ``minimum`` updates (default :data:`MIN_UPDATES`,
    :func:`parts_for`), else one ``call(0, count)`` here.

    ``call`` must write only its own range's outputs and be safe on several threads at once (its
    own workspace). Every range is waited for before an error is raised (the first in order).
    ``align``: every inner bound a multiple of it (:func:`ranges`). ``minimum``: a pass whose
    second thread pays later than a model step's does (a read-only pass that one core's memory
    bandwidth already feeds, a BLAS product on few states) states its own.
    """
    spans = ranges(count, parts_for(count, updates_per_item, minimum), align)
    in_parts(lambda i: call(*spans[i]), len(spans))
