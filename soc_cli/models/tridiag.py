"""Batched tridiagonal solves: ``R`` independent systems of size ``n``, one per row.

Row ``k`` of the ``(R, n)`` arrays ``lower, diag, upper, rhs`` is the system
``lower[k, i] s[k, i-1] + diag[k, i] s[k, i] + upper[k, i] s[k, i+1] = rhs[k, i]``, ``i = 0..n-1``;
``lower[:, 0]`` and ``upper[:, -1]`` are ignored.

Two kernels compute the same thing; ``KERNELS`` is the table, :func:`kernel` the one in force.

``"numba"``
    Gaussian elimination without pivoting (the Thomas algorithm) written in the arithmetic of
    LAPACK's ``dgtsv`` when it does not pivot (``fact = l_i / d'_{i-1}``, ``d'_i = d_i - fact
    u_{i-1}``, ``b'_i = b_i - fact b'_{i-1}``, ``s_i = (b'_i - u_i s_{i+1}) / d'_i``), compiled by
    numba. Blocks of rows are swept together, one row per SIMD lane: a row's arithmetic is the
    same scalar IEEE sequence in every lane (no fastmath, so no reassociation and no FMA
    contraction), so its bits do not depend on the block, the batch or the machine's vector width.
``"lapack"``
    One ``scipy.linalg.lapack.dgtsv`` call on the block-diagonal stack of all rows. The zero
    couplings between blocks make every block's elimination exact and separate, so here too a
    row's bits do not depend on the batch.

No pivoting: the numba kernel requires each matrix to be diagonally dominant by rows,
``|diag_i| >= |lower_i| + |upper_i|`` (strictly somewhere), under which elimination without
pivoting is stable; the implicit heat schemes guarantee it (``diag = 1 + eta dt + 2 r`` against
off-diagonals ``-r``, ``-2 r`` at a mirrored ghost node, ``r >= 0``). It does not detect a zero
pivot (the result is then inf/nan, which the model checks catch). ``dgtsv`` pivots by columns:
it swaps rows ``i`` and ``i+1`` when ``|d'_i| < |lower_{i+1}|``, which row dominance does not
exclude (in heat1d: a cold node under the ``K`` floor next to a hot one). Where it does not swap,
the two kernels run the same operations in the same order and agree bitwise (scipy's OpenBLAS
``dgtsv`` has no FMA contraction): heat1d's paper trajectories, and any constant ``K``. Where it
swaps they differ by rounding: <= 5e-14 relative at heat1d's default step from arbitrary 0-300 F
states, up to ~eps * cond for stiff steps (5e-11 at dt = 20 s, n = 1000, where cond ~ 1e6).
The tests allow ``max(1e-12, 4 eps cond)``.

Which kernel: the environment variable ``SOC_KERNEL`` = ``auto`` (default: numba when it can be
imported, else lapack, silently), ``numba`` or ``lapack``, read at the first solve; it is not a
model parameter, so it changes no config hash. :func:`use_kernel` switches for a block of code
(tests, benchmarks).

Threads: the compiled kernels are serial on purpose (no ``prange``). numba's default
(workqueue) threading layer aborts the process when two Python threads call parallel code at
once, even with ``set_num_threads(1)`` (numba issues 8563, 9288), and the stages call the model
beside a second thread of their own. The kernels release the GIL (``nogil``) instead, and the
models split a large batch by rollouts over plain Python threads (:mod:`soc_cli.numerics.threads`,
``SOC_MODEL_THREADS``), each thread stepping its own rows into one output; an executor's worker
processes step on one thread. Measured 2026-12 with bench/run.py's step benchmark on a 2-core
Linux VM before that: ``prange`` over blocks of rows reached 2x the serial sweep when the other
core was idle (heat1d n = 100, B = 1000: 400 against 190 M state updates/s) and half of it when
another process held that core (B = 10^4: 93 against 186).

Compilation: numba is imported at the first numba solve, not at import (a process that never
steps a model does not pay its ~0.25 s). Each kernel compiles at its first call (heat1d's sweep
~0.8 s, :func:`solve_rows` ~0.5 s) and is cached next to its source (``__pycache__``, or
``NUMBA_CACHE_DIR``): a later process's first step costs ~0.25 s, nearly all numba's import.
"""

from __future__ import annotations

import contextlib
import os
from typing import Iterator

import numpy as np
from scipy.linalg import lapack

from ..errors import ModelError, NumericalError
from ..numerics import jit

__all__ = ["KERNELS", "available", "kernel", "use_kernel", "solve_rows", "compiled", "lanes_for"]

KERNELS = ("numba", "lapack")
_ENV = "SOC_KERNEL"
_active: str | None = None  # resolved from the environment at the first solve


def _numba():
    """The numba module, or ``None`` with the reason when it cannot be imported here."""
    return jit.numba_module()


def _resolve(value: str | None) -> str:
    """The kernel named by a value of ``SOC_KERNEL`` (``None``: unset)."""
    name = (value or "auto").strip().lower()
    if name == "auto":
        return "numba" if _numba()[0] is not None else "lapack"
    if name not in KERNELS:
        raise ModelError(f"{_ENV}={value!r}: expected one of auto, {', '.join(KERNELS)}")
    if name == "numba" and _numba()[0] is None:
        raise ModelError(f"{_ENV}=numba, but numba cannot be imported ({_numba()[1]})")
    return name


def available() -> tuple[str, ...]:
    """The kernels this process can run (numba only where it imports)."""
    return tuple(k for k in KERNELS if k != "numba" or _numba()[0] is not None)


def kernel() -> str:
    """The kernel in force, one of :data:`KERNELS`."""
    global _active
    if _active is None:
        _active = _resolve(os.environ.get(_ENV))
    return _active


@contextlib.contextmanager
def use_kernel(name: str) -> Iterator[str]:
    """Use kernel ``name`` (``auto``, ``numba`` or ``lapack``) inside the ``with`` block."""
    global _active
    previous, _active = _active, _resolve(name)
    try:
        yield _active
    finally:
        _active = previous


compiled = jit.compiled   # numba's compile, shared with the numerics' kernels


def lanes_for(n: int, rows_per_node: int) -> int:
    """How many rows to sweep together, for a workspace of ``(rows_per_node * n, lanes)``.

    Any value gives the same bits; this one is for speed within a memory bound (measured on
    heat1d's sweep). A row at a time is latency-bound: each node waits for the previous node's
    division. 16-24 lanes fill the vector units (n = 100: 4 lanes 120, 24 lanes 200 M updates/s;
    32 lanes fall back at n = 1000 as the workspace leaves L2). So: at most 24 lanes and at most
    2 MiB of workspace, or a single lane (``rows_per_node`` rows of ``n``) beyond that. Four lanes
    would still run ~2x faster at n = 10^5 .. 10^6, but their workspace would outgrow a small
    batch's state. Callers cap lanes at ``B``.
    """
    return int(min(24, max(1, (1 << 18) // (rows_per_node * max(n, 1)))))


def _thomas_rows(lower, diag, upper, rhs, out, work):  # pragma: no cover - compiled by numba
    """The numba kernel of :func:`solve_rows`; ``work`` is ``(n, lanes)`` and holds ``d'``.

    Lane ``g`` is row ``r0 + g``; ``out`` holds ``b'``, then the solution (``out`` may be ``rhs``:
    each entry is read before it is written). The inner loops run over lanes (independent rows)
    and are the ones LLVM vectorizes; reading the rows in place beats copying them lane-major
    here (~190 against ~75 M unknowns/s at n = 100), unlike in heat1d's heavier fused sweep.
    """
    R, n = rhs.shape
    lanes = work.shape[1]
    for r0 in range(0, R, lanes):
        m = min(lanes, R - r0)
        for g in range(m):
            work[0, g] = diag[r0 + g, 0]
            out[r0 + g, 0] = rhs[r0 + g, 0]
        for i in range(1, n):
            for g in range(m):
                fact = lower[r0 + g, i] / work[i - 1, g]
                work[i, g] = diag[r0 + g, i] - fact * upper[r0 + g, i - 1]
                out[r0 + g, i] = rhs[r0 + g, i] - fact * out[r0 + g, i - 1]
        for g in range(m):
            out[r0 + g, n - 1] = out[r0 + g, n - 1] / work[n - 1, g]
        for i in range(n - 2, -1, -1):
            for g in range(m):
                out[r0 + g, i] = (out[r0 + g, i] - upper[r0 + g, i] * out[r0 + g, i + 1]) / work[i, g]
    return out


def _validate(lower, diag, upper, rhs, out) -> tuple[np.ndarray, ...]:
    arrays = []
    shape = np.shape(rhs)
    for name, a in (("lower", lower), ("diag", diag), ("upper", upper), ("rhs", rhs)):
        a = np.ascontiguousarray(a, dtype=np.float64)
        if a.ndim != 2 or a.shape != shape or a.shape[1] == 0:
            raise ValueError(f"solve_rows: {name} must have shape (R, n) = {shape} with n >= 1, got {a.shape}")
        arrays.append(a)
    if out is not None and (not isinstance(out, np.ndarray) or out.shape != shape or out.dtype != np.float64
                            or not out.flags.c_contiguous or not out.flags.writeable):
        raise ValueError(f"solve_rows: out must be a writable C-contiguous float64 array of shape {shape}")
    return tuple(arrays)


def solve_rows(lower: np.ndarray, diag: np.ndarray, upper: np.ndarray, rhs: np.ndarray,
               out: np.ndarray | None = None) -> np.ndarray:
    """Solve ``R`` independent tridiagonal systems, one per row, by the kernel in force.

    Parameters
    ----------
    lower, diag, upper, rhs : (R, n) arrays
        Row ``k``, equation ``i``: ``lower[k, i] s[k, i-1] + diag[k, i] s[k, i]
        + upper[k, i] s[k, i+1] = rhs[k, i]``; ``lower[:, 0]`` and ``upper[:, -1]`` are ignored.
        Each row's matrix must be diagonally dominant (no pivoting). Not modified.
    out : (R, n) array, optional
        Writable C-contiguous float64 array for the result; may be ``rhs`` itself (not one of
        the coefficient arrays).

    Returns
    -------
    (R, n) array
        ``s``. Row ``k`` depends on row ``k`` of the inputs only, bitwise.

    Raises
    ------
    ValueError
        Shapes differ or are not ``(R, n)`` (a bug of the caller).
    NumericalError
        The LAPACK kernel met an exactly zero pivot; the numba kernel returns inf/nan there
        instead, which the model checks catch.
    """
    lower, diag, upper, rhs = _validate(lower, diag, upper, rhs, out)
    R, n = rhs.shape
    if out is None:
        out = np.empty((R, n))
    if R == 0:
        return out
    return _SOLVERS[kernel()](lower, diag, upper, rhs, out)


def _solve_numba(lower, diag, upper, rhs, out):
    n = rhs.shape[1]
    work = np.empty((n, min(rhs.shape[0], lanes_for(n, 1))))
    return compiled(_thomas_rows)(lower, diag, upper, rhs, out, work)


def _solve_lapack(lower, diag, upper, rhs, out):
    R, n = rhs.shape
    if R * n == 1:  # dgtsv's wrapper wants a sub-diagonal of length >= 1
        np.divide(rhs, diag, out=out)
        return out
    dl = lower.copy()
    dl[:, 0] = 0.0  # no coupling between the blocks of different rows
    du = upper.copy()
    du[:, -1] = 0.0
    _, _, _, sol, info = lapack.dgtsv(dl.ravel()[1:], diag.ravel().copy(), du.ravel()[:-1], rhs.ravel().copy(),
                                      overwrite_dl=1, overwrite_d=1, overwrite_du=1, overwrite_b=1)
    if info != 0:
        raise NumericalError(f"solve_rows: zero pivot in the tridiagonal solve (LAPACK dgtsv info {info})")
    out[...] = sol.reshape(R, n)
    return out


_SOLVERS = {"numba": _solve_numba, "lapack": _solve_lapack}
