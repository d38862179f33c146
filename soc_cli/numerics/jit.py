"""numba, imported on first need, and the one way soc compiles a kernel with it.

Shared by the models' step kernels (:mod:`soc_cli.models.tridiag`, which also chooses between
its kernels by ``SOC_KERNEL``) and the numerics' fused per-step passes
(:mod:`soc_cli.numerics.simulation.kernels`). numba is imported at the first compiled call, not
at import: a process that never needs it does not pay its ~0.25 s.
"""

from __future__ import annotations

import functools
import os
from typing import Callable

from . import threads

__all__ = ["numba_module", "compiled", "enabled", "all_finite", "copy_finite"]


@functools.cache
def numba_module():
    """``(numba, None)``, or ``(None, reason)`` when it cannot be imported here."""
    try:
        import numba
    except Exception as err:  # not installed, or no build for this platform/numpy
        return None, f"{type(err).__name__}: {err}"
    return numba, None


def enabled() -> bool:
    """Whether the numerics' compiled kernels run: numba imports and ``SOC_KERNEL`` is not
    ``lapack`` (the setting that keeps the models off numba keeps these off it too)."""
    return (os.environ.get("SOC_KERNEL") or "auto").strip().lower() != "lapack" and numba_module()[0] is not None


_compiled: dict[Callable, Callable] = {}


def compiled(py_func: Callable) -> Callable:
    """``py_func`` compiled by numba (once per process; machine code cached on disk).

    Serial, IEEE (no fastmath: no reassociation, no FMA contraction, so a kernel's bits are its
    source's scalar operations in order) and with numpy's error model: a float division is a
    plain division (inf/nan), not a zero test with an exception path, which would keep LLVM from
    vectorizing the loops. Call only when numba imports.
    """
    fn = _compiled.get(py_func)
    if fn is None:
        jit = functools.partial(numba_module()[0].njit, error_model="numpy", nogil=True)
        try:
            fn = jit(cache=True)(py_func)
        except RuntimeError:  # no writable cache directory anywhere: compile in every process
            fn = jit(cache=False)(py_func)
        _compiled[py_func] = fn
    return fn


def all_finite(a) -> bool:
    """``np.isfinite(a).all()`` for a float64 array, one compiled pass without the boolean
    temporary where numba runs (the exponent bits of every element; an OR reduction of integers
    vectorizes, a float one does not without fastmath)."""
    import numpy as np

    if not enabled() or a.dtype != np.float64 or not a.flags.c_contiguous:
        return bool(np.isfinite(a).all())
    bits = a.reshape(-1).view(np.uint64)
    kernel = compiled(_any_nonfinite)
    bad: list[bool] = []     # one flag per range (list.append is atomic)
    threads.over_ranges(lambda lo, hi: bad.append(kernel(bits[lo:hi])), bits.size, 1,   # on threads when very large
                        minimum=threads.READ_UPDATES)
    return not any(bad)


def _any_nonfinite(bits):  # pragma: no cover - compiled by numba
    mask = 0x7FF0000000000000
    bad = 0
    for i in range(bits.size):
        bad |= (bits[i] & mask) == mask
    return bad != 0


def copy_finite(dst, src) -> bool:
    """``dst[...] = src`` and whether every element is finite, in one pass where numba runs (the
    copy reads every element anyway: its bits copied as integers, their exponents tested on the
    way). ``dst`` and ``src``: float64 arrays of one shape, not overlapping."""
    import numpy as np

    if (not enabled() or dst.dtype != np.float64 or src.dtype != np.float64 or dst.shape != src.shape
            or not dst.flags.c_contiguous or not src.flags.c_contiguous):
        dst[...] = src
        return bool(np.isfinite(dst).all())
    to, frm = dst.reshape(-1).view(np.uint64), src.reshape(-1).view(np.uint64)
    kernel = compiled(_copy_any_nonfinite)
    bad: list[bool] = []
    threads.over_ranges(lambda lo, hi: bad.append(kernel(to[lo:hi], frm[lo:hi])), frm.size, 1,
                        minimum=threads.COPY_UPDATES)
    return not any(bad)


def _copy_any_nonfinite(to, frm):  # pragma: no cover - compiled by numba
    mask = 0x7FF0000000000000
    bad = 0
    for i in range(frm.size):
        v = frm[i]
        to[i] = v
        bad |= (v & mask) == mask
    return bad != 0
