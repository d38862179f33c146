"""State-sized output arrays handed out again once their holder has dropped them.

At 10^6 states a model step's output is 8 MB per rollout. glibc maps every allocation above
32 MB afresh, and the kernel faults in and zeroes a fresh array's pages on first touch: measured
2-3 ms per rollout-step of heat2d at n = 1000 (14.5 against 17.2 ms on one thread, 7.2 against
9.4 on two), a sixth of the step. The loops that step a model (the Monte Carlo, the EnKF, the
normal equations, the identification experiments) drop the state they stepped from as soon as
they hold the next one, so the array a step returned two calls ago is usually free again.

:class:`Recycler` keeps the arrays it handed out and gives one back when nobody else holds it
any more (its reference count says so: the recycler's own list is then the only holder; a view
of the array, anywhere, holds it too). A free array of another shape, or beyond the one reused,
is let go at once, so at most one free array is held between calls; :func:`release` lets go of
every free one (the stages call it after each stage, the Monte Carlo at each new batch).

Only for outputs that their kernel writes whole before reading (the built-in models' compiled
steps, tested with arrays filled with NaN): a recycled array's old values are never seen.
"""

from __future__ import annotations

import functools
import sys
import threading
import weakref

import numpy as np

from . import threads

__all__ = ["Recycler", "Workspaces", "RecycledArrays", "release", "fresh", "zeros"]

# A new array at least this large has its pages faulted in by every thread at once (:func:`fresh`).
FAULT_BYTES = 16 * 2**20


def fresh(shape: tuple[int, ...]) -> np.ndarray:
    """A new float64 array of ``shape``, its pages faulted in on the threads of :mod:`.threads`
    when it is large (zeros written; the contents are arbitrary to the caller).

    A new large array is mapped afresh and each of its pages is faulted in and zeroed on first
    touch; on a virtual machine that gives freed memory back to its host, a page the guest has
    not used lately costs the host's fault as well. One thread faulted 0.8 GB in 0.5-1.4 s,
    two threads in 0.3-0.5 s (2-core VM, 2026-12-21); the loop that then writes the array
    runs on pages already there.
    """
    return _fresh(shape)[0]


def zeros(shape: tuple[int, ...]) -> np.ndarray:
    """``np.zeros(shape)``, a large one faulted in on the threads (:func:`fresh`)."""
    out, zeroed = _fresh(shape)
    if not zeroed:
        out.fill(0.0)
    return out


def _fresh(shape: tuple[int, ...]) -> tuple[np.ndarray, bool]:
    """:func:`fresh`, and whether its contents are zeros (a large one's are: faulting it in wrote them)."""
    out = np.empty(shape)
    if out.nbytes < FAULT_BYTES:
        return out, False
    flat = out.reshape(-1)
    # np.copyto releases the GIL: the threads fault their own ranges at once
    threads.over_ranges(lambda lo, hi: np.copyto(flat[lo:hi], 0.0), flat.size, 1, align=512)
    return out, True

_RECYCLERS: "weakref.WeakSet[Recycler]" = weakref.WeakSet()


def _free_count() -> int:
    """The reference count of an array held only by a list, seen from the scan in
    :meth:`Recycler.empty` (the list, the loop's name, the call's argument)."""
    kept = [np.empty(1)]
    for array in kept:
        return sys.getrefcount(array)
    raise AssertionError


_FREE = _free_count()


class Recycler:
    """Output arrays of one model's steps (see the module docstring).

    ``lasting``: a stage's own large result arrays, the same shape again and again within the
    stage (evaluate's sums over runs per controller, optimize's belief means per residual). Their
    free arrays are kept through :func:`release` and let go by ``release(lasting=True)``, which
    the stages call when they end (code that runs the numerics outside a stage calls it itself
    to give that memory back). At 10^6 states each is ~1 GB, and a fresh one is faulted in page
    by page (0.4-6 GB/s measured on a 2-core VM, 2026-12-21) where a reused one is not.
    """

    def __init__(self, keep: int = 4, lasting: bool = False) -> None:
        self.keep = keep
        self.lasting = lasting
        self._kept: list[np.ndarray] = []
        self._lock = threading.Lock()
        _RECYCLERS.add(self)

    def empty(self, shape: tuple[int, ...]) -> np.ndarray:
        """A float64 array of ``shape`` with arbitrary contents: a free one of this recycler's,
        else a new one."""
        return self._take(shape)[0]

    def _take(self, shape: tuple[int, ...]) -> tuple[np.ndarray, bool]:
        """:meth:`empty`, and whether the array is known to hold zeros (a new large one)."""
        shape = tuple(int(s) for s in shape)
        zeroed = False
        with self._lock:
            found = None
            kept = []
            for array in self._kept:
                if sys.getrefcount(array) > _FREE:
                    kept.append(array)                 # still held: tracked until it is free
                elif found is None and array.shape == shape:
                    found = array
                # else: free, and not the one reused: let go
            if found is None:
                found, zeroed = _fresh(shape)
            kept.append(found)
            self._kept = kept[-self.keep:]
            return found, zeroed

    def release(self) -> None:
        """Let go of every free array (the ones still held elsewhere stay tracked)."""
        with self._lock:
            kept = []
            for array in self._kept:
                if sys.getrefcount(array) > _FREE:
                    kept.append(array)
            self._kept = kept

    def zeros(self, shape: tuple[int, ...]) -> np.ndarray:
        """:meth:`empty`, filled with zeros (``np.zeros``'s values; a new large array holds them
        already)."""
        out, zeroed = self._take(shape)
        if not zeroed:
            out.fill(0.0)
        return out

    def __reduce__(self):   # a copied or pickled model gets a recycler of its own
        return (Recycler, (self.keep, self.lasting))


class Workspaces:
    """A kernel's scratch arrays of several shapes, one :class:`Recycler` per shape (so that
    asking for one shape never lets go of another's free array). For a model's fixed
    workspaces (their shapes depend on the grid only, a few MB each at 10^6 states); the arrays
    of calls running at once on several threads are held by those calls, so never shared."""

    def __init__(self) -> None:
        self._by_shape: dict[tuple[int, ...], Recycler] = {}
        self._lock = threading.Lock()

    def empty(self, shape: tuple[int, ...]) -> np.ndarray:
        shape = tuple(int(s) for s in shape)
        with self._lock:
            recycler = self._by_shape.get(shape)
            if recycler is None:
                recycler = self._by_shape[shape] = Recycler()
        return recycler.empty(shape)

    def __reduce__(self):
        return (Workspaces, ())


class RecycledArrays:
    """Mixin of the built-in models: their compiled step's output arrays (``_outputs``) and
    scratch arrays (``_workspace(shape)``), reused between calls. Only for arrays the kernel
    writes whole before it reads them (tested with NaN); a copied model gets its own."""

    @functools.cached_property
    def _outputs(self) -> Recycler:
        return Recycler()

    @functools.cached_property
    def _scratch(self) -> Workspaces:
        return Workspaces()

    def _workspace(self, shape: tuple[int, ...]) -> np.ndarray:
        return self._scratch.empty(shape)


def release(lasting: bool = False) -> None:
    """:meth:`Recycler.release` on every recycler of this process (the ``lasting`` ones too
    where ``lasting``: at a stage's end)."""
    for recycler in list(_RECYCLERS):
        if lasting or not recycler.lasting:
            recycler.release()
