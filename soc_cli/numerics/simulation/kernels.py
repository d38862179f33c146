"""Evaluate's per-step passes over a batch of states, fused: one sweep of ``x (R, n_x)``.

After each model step the Monte Carlo needs, per run, the task's state term
``w_k mean_i (x_i - target_i)^2`` and whether every state is within ``target +/- band``, and per
block of :data:`~soc_cli.numerics.simulation.montecarlo.BLOCK` runs the sums over runs of the
deviation ``e = x - x_nominal_k`` and of ``e^2``. In numpy that is ~12 passes over ``(R, n_x)``
arrays and as many temporaries; :func:`step_statistics` makes them one compiled sweep (numba, as
:mod:`soc_cli.models.tridiag`'s steps; the numpy reference when numba is missing or
``SOC_KERNEL=lapack``, :func:`soc_cli.numerics.jit.enabled`).

Bits. The compiled sweep runs numpy's own operations in numpy's order, so its results are the
reference's bits (tested bitwise): the state term is numpy's pairwise sum of the row
(``pairwise_sum`` of numpy's ``umath/loops_utils.h.src``: blocks of <= 128 elements summed in
8 interleaved partial sums, halves split at a multiple of 8), divided by ``n_x`` and then
multiplied by ``w_k`` (``np.mean``); the block sums add the block's rows one after another in
run order (numpy's ``sum(axis=0)`` of a C-ordered block). No fastmath, so no reassociation and
no FMA contraction. A run's results depend on its own row only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import jit, threads

__all__ = ["StepStatistics", "step_statistics"]


@dataclass(frozen=True)
class StepStatistics:
    """What :func:`step_statistics` gives for a batch of ``R`` runs at one time.

    Attributes
    ----------
    state : (R,) ``w_k mean_i (x_i - target_i)^2``
    in_band : (R,) bool, every state within ``target +/- band`` (NaN is outside), or None
    total, squares : (blocks, n_x) sums over each block of runs of ``e`` and ``e * e``
    """

    state: np.ndarray
    in_band: np.ndarray | None
    total: np.ndarray
    squares: np.ndarray


def step_statistics(x: np.ndarray, x_ref: np.ndarray, target: np.ndarray, band: float | None, weight: float,
                    block: int) -> StepStatistics:
    """The state term, band test and deviation block sums of a batch of states in one sweep.

    Parameters
    ----------
    x : (R, n_x) array, C-contiguous float64 (a model's checked result)
    x_ref : (n_x,) the nominal state the deviations ``e = x - x_ref`` are taken from
    target : (n_x,) the task's target
    band : float or None (no band test)
    weight : float, the state weight ``w_k`` of this time
    block : int, runs per block of the sums (the last block may be short)

    Returns
    -------
    StepStatistics
        The reference's bits (:func:`_reference`), whichever implementation runs.
    """
    if jit.enabled():
        return _compiled_statistics(x, x_ref, target, band, weight, block)
    return _reference(x, x_ref, target, band, weight, block)


def _reference(x, x_ref, target, band, weight, block) -> StepStatistics:
    """The numpy passes the sweep replaces (what montecarlo computed step by step)."""
    with np.errstate(over="ignore", invalid="ignore"):     # a diverged run is named by the caller
        state = weight * np.mean((x - target) ** 2, axis=-1)
        ok = None
        if band is not None:
            d = x - target
            ok = ((d <= band) & (d >= -band)).all(axis=1)
        e = x - x_ref
        starts = range(0, x.shape[0], block)
        total = np.empty((len(starts), x.shape[1]))
        squares = np.empty_like(total)
        for j, b in enumerate(starts):
            blk = e[b:b + block]
            total[j] = blk.sum(axis=0)
            squares[j] = (blk * blk).sum(axis=0)
    return StepStatistics(state, ok, total, squares)


def _compiled_statistics(x, x_ref, target, band, weight, block) -> StepStatistics:
    x = np.ascontiguousarray(x, dtype=np.float64)
    R, n = x.shape
    blocks = -(-R // block)
    state = np.empty(R)
    ok = np.empty(R, dtype=np.bool_)
    total = np.zeros((blocks, n))
    squares = np.zeros((blocks, n))
    x_ref = np.ascontiguousarray(x_ref, dtype=np.float64)
    target = np.ascontiguousarray(target, dtype=np.float64)
    tested = band is not None
    band = float(band) if tested else np.inf
    kernel = _kernel()
    # on threads (threads.py): part i sweeps the states columns[i] of every run (its block sums
    # and its own band flags) and the runs rows[i] (their state terms): the same operations in
    # the same order per state and per run as one sweep, so the same bits
    parts = threads.parts_for(R, n)
    columns, rows = threads.ranges(n, parts), threads.ranges(R, parts)
    flags = [ok] + [np.empty(R, dtype=np.bool_) for _ in range(parts - 1)]

    def part(i: int) -> None:
        kernel(x, x_ref, target, band, float(weight), int(block), (state, flags[i], total, squares),
               (np.empty((4, 64), dtype=np.int64), np.empty(64)), columns[i], rows[i])

    threads.in_parts(part, parts)
    for other in flags[1:]:
        ok &= other
    return StepStatistics(state, ok if tested else None, total, squares)


def _kernel():
    """The compiled sweep; its leaf compiled first and bound to the name the sweep calls (numba
    resolves a global at compile time and calls only compiled functions)."""
    global _leaf
    if _leaf is _leaf_source:
        _leaf = jit.compiled(_leaf_source)
    return jit.compiled(_sweep)


def _leaf_source(x, r, target, lo, m):  # pragma: no cover - compiled by numba
    """numpy's pairwise_sum leaf (``m <= 128``) of ``(x[r, i] - target[i])^2``, ``i = lo..lo+m-1``."""
    if m < 8:
        res = 0.0
        for i in range(lo, lo + m):
            d = x[r, i] - target[i]
            res += d * d
        return res
    d = x[r, lo] - target[lo]
    r0 = d * d
    d = x[r, lo + 1] - target[lo + 1]
    r1 = d * d
    d = x[r, lo + 2] - target[lo + 2]
    r2 = d * d
    d = x[r, lo + 3] - target[lo + 3]
    r3 = d * d
    d = x[r, lo + 4] - target[lo + 4]
    r4 = d * d
    d = x[r, lo + 5] - target[lo + 5]
    r5 = d * d
    d = x[r, lo + 6] - target[lo + 6]
    r6 = d * d
    d = x[r, lo + 7] - target[lo + 7]
    r7 = d * d
    i = 8
    stop = m - m % 8
    while i < stop:
        j = lo + i
        d = x[r, j] - target[j]
        r0 += d * d
        d = x[r, j + 1] - target[j + 1]
        r1 += d * d
        d = x[r, j + 2] - target[j + 2]
        r2 += d * d
        d = x[r, j + 3] - target[j + 3]
        r3 += d * d
        d = x[r, j + 4] - target[j + 4]
        r4 += d * d
        d = x[r, j + 5] - target[j + 5]
        r5 += d * d
        d = x[r, j + 6] - target[j + 6]
        r6 += d * d
        d = x[r, j + 7] - target[j + 7]
        r7 += d * d
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < m:
        d = x[r, lo + i] - target[lo + i]
        res += d * d
        i += 1
    return res


_leaf = _leaf_source


def _sweep(x, x_ref, target, band, weight, block, out, scratch, columns, runs):  # pragma: no cover - compiled by numba
    """The compiled sweep: the band test and block sums of the states ``columns = (c0, c1)`` (one
    loop over them for four runs at a time), then for the runs ``runs = (r0, r1)`` the pairwise
    sum of their squared distances to the target. ``out``: the results ``(state, ok, total,
    squares)`` (``ok``: the band test over these columns only); ``scratch``: the pairwise sum's
    ``(stack, values)``."""
    state, ok, total, squares = out
    stack, values = scratch
    R, n = x.shape
    c0, c1 = columns
    r0, r1 = runs
    # Rows of a block in groups of four: each group adds its rows to the block sums one after
    # another (run order, numpy's sequential sum(axis=0)) with one load and store of the sums.
    g = 0
    while g < R:
        b = g // block
        rows = min(4, R - g, (b + 1) * block - g)
        if rows == 4:
            in0 = in1 = in2 = in3 = True
            for j in range(c0, c1):
                t, xr, xn = total[b, j], x_ref[j], target[j]
                q = squares[b, j]
                x0, x1, x2, x3 = x[g, j], x[g + 1, j], x[g + 2, j], x[g + 3, j]
                d = x0 - xn
                in0 = in0 & (d <= band) & (d >= -band)
                d = x1 - xn
                in1 = in1 & (d <= band) & (d >= -band)
                d = x2 - xn
                in2 = in2 & (d <= band) & (d >= -band)
                d = x3 - xn
                in3 = in3 & (d <= band) & (d >= -band)
                e = x0 - xr
                t += e
                q += e * e
                e = x1 - xr
                t += e
                q += e * e
                e = x2 - xr
                t += e
                q += e * e
                e = x3 - xr
                t += e
                q += e * e
                total[b, j] = t
                squares[b, j] = q
            ok[g], ok[g + 1], ok[g + 2], ok[g + 3] = in0, in1, in2, in3
        else:
            for r in range(g, g + rows):
                inside = True
                for j in range(c0, c1):
                    xj = x[r, j]
                    d = xj - target[j]
                    inside = inside & (d <= band) & (d >= -band)
                    e = xj - x_ref[j]
                    total[b, j] += e
                    squares[b, j] += e * e
                ok[r] = inside
        g += rows
    for r in range(r0, r1):
        # numpy's recursive pairwise_sum over the row, as an explicit post-order walk:
        # stack rows are (lo, m, phase); values holds a node's finished left half
        top = 0
        stack[0, 0] = 0
        stack[1, 0] = n
        stack[2, 0] = 0
        ret = 0.0
        while top >= 0:
            lo = stack[0, top]
            m = stack[1, top]
            if m <= 128:
                ret = _leaf(x, r, target, lo, m)
                top -= 1
                continue
            half = m // 2
            half -= half % 8
            phase = stack[2, top]
            if phase == 0:
                stack[2, top] = 1
                top += 1
                stack[0, top] = lo
                stack[1, top] = half
                stack[2, top] = 0
            elif phase == 1:
                values[top] = ret
                stack[2, top] = 2
                top += 1
                stack[0, top] = lo + half
                stack[1, top] = m - half
                stack[2, top] = 0
            else:
                ret = values[top] + ret
                top -= 1
        state[r] = weight * ((0.0 + ret) / n)
