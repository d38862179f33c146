"""Evaluate's per-step passes over a batch of states, fused: one sweep of ``x (R, n_x)``.

After each model step the Monte Carlo needs, per run, the task's state term
``w_k mean_i (x_i - target_i)^2`` and whether every state is within ``target +/- band``, and per
block of :data:`~soc_cli.numerics.simulation.montecarlo.BLOCK` runs the sums over runs of the
deviation ``e = x - x_nominal_k`` and of ``e^2``. In numpy that is ~12 passes over ``(R, n_x)``
arrays and as many temporaries; :func:`step_statistics` makes them one compiled sweep (numba, as
:mod:`soc_cli.models.tridiag`'s steps; the numpy reference when numba is missing or
``SOC_KERNEL=lapack``, :func:`soc_cli.numerics.jit.enabled`).

:func:`state_terms` is the state term alone, for any batch (TaskCost.state_term uses it where
every state weighs alike): the same leaves, no ``(R, n_x)`` temporaries.

Speed. The sweep reads ``x`` once, tile by tile (whole pairwise-sum leaves, ~2048 states, whose
block sums, target and nominal stay in cache) and four runs at a time: a vectorized loop over the
tile's states does the band test, the block sums and the squares ``(x - target)^2`` (into a
tile-sized scratch, the four runs interleaved), then the four runs' leaf sums are taken from
that scratch, their 32 partial sums at once. Inner loops run over 1-D views with one index:
LLVM vectorizes those, not the same loops on 2-D indices. Measured 2026-12-21 (2-core VM,
:func:`_compiled_statistics`): 50 runs x 10^6 states, 84-92 -> 33.5 ms on two threads (the
sweep before: two reads of ``x``, scalar), ~12 GB/s; 200 x 10^4, 3.7-4.6 -> 1.4-2.4 ms.

Bits. The compiled sweep runs numpy's own operations in numpy's order, so its results are the
reference's bits (tested bitwise): the state term is numpy's pairwise sum of the row
(``pairwise_sum`` of numpy's ``umath/loops_utils.h.src``: blocks of <= 128 elements summed in
8 interleaved partial sums, halves split at a multiple of 8), divided by ``n_x`` and then
multiplied by ``w_k`` (``np.mean``); the block sums add the block's rows one after another in
run order (numpy's ``sum(axis=0)`` of a C-ordered block). No fastmath, so no reassociation and
no FMA contraction. A run's results depend on its own row only.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from .. import jit, threads

__all__ = ["StepStatistics", "step_statistics", "state_terms"]


@dataclass(frozen=True)
class StepStatistics:
    """What :func:`step_statistics` gives for a batch of ``R`` runs at one time.

    Attributes
    ----------
    state : (R,) ``w_k mean_i (x_i - target_i)^2``
    in_band : (R,) bool, every state within ``target +/- band`` (NaN is outside), or None
    total, squares : (blocks, n_x) sums over each block of runs of ``e`` and ``e * e`` (None
        where :func:`step_statistics` added them into the caller's arrays)
    """

    state: np.ndarray
    in_band: np.ndarray | None
    total: np.ndarray | None
    squares: np.ndarray | None


def step_statistics(x: np.ndarray, x_ref: np.ndarray, target: np.ndarray, band: float | None, weight: float,
                    block: int, into: tuple[np.ndarray, np.ndarray] | None = None) -> StepStatistics:
    """The state term, band test and deviation block sums of a batch of states in one sweep.

    Parameters
    ----------
    x : (R, n_x) array, C-contiguous float64 (a model's checked result)
    x_ref : (n_x,) the nominal state the deviations ``e = x - x_ref`` are taken from
    target : (n_x,) the task's target
    band : float or None (no band test)
    weight : float, the state weight ``w_k`` of this time
    block : int, runs per block of the sums (the last block may be short)
    into : ``(total, squares)``, two ``(n_x,)`` C-contiguous float64 arrays, or None: the block
        sums are added into them, block after block (``total += total_j``, j = 0, 1, ...: the
        bits of adding the returned sums one by one), tile by tile while they are in cache,
        and not returned (``StepStatistics.total`` and ``squares`` are then None)

    Returns
    -------
    StepStatistics
        The reference's bits (:func:`_reference`), whichever implementation runs.
    """
    if into is not None:
        n = np.shape(x)[-1]
        for a in into:
            if a.shape != (n,) or a.dtype != np.float64 or not a.flags.c_contiguous or not a.flags.writeable:
                raise ValueError(f"step_statistics: into must be two writable C-contiguous float64 ({n},) arrays")
    if jit.enabled():
        return _compiled_statistics(x, x_ref, target, band, weight, block, into)
    swept = _reference(x, x_ref, target, band, weight, block)
    if into is None:
        return swept
    with np.errstate(over="ignore", invalid="ignore"):
        for j in range(swept.total.shape[0]):
            np.add(into[0], swept.total[j], out=into[0])
            np.add(into[1], swept.squares[j], out=into[1])
    return StepStatistics(swept.state, swept.in_band, None, None)


def state_terms(x: np.ndarray, target: np.ndarray, weight: float) -> np.ndarray | None:
    """``weight * mean((x - target)^2, axis=-1)`` of a batch ``x (R, n)`` with numpy's bits, in
    one compiled read of ``x`` without the two ``(R, n)`` temporaries (TaskCost.state_term at
    10^6 states: 16 MB of fresh pages per row). None where it does not apply (numba off, or ``x``
    not a C-contiguous 2-D float64 array): the caller's numpy then."""
    if (not jit.enabled() or not isinstance(x, np.ndarray) or x.ndim != 2 or x.dtype != np.float64
            or not x.flags.c_contiguous or x.shape[1] == 0):
        return None
    R, n = x.shape
    target = np.ascontiguousarray(np.broadcast_to(target, (n,)), dtype=np.float64)
    _kernels()
    leaves = _layout(n)[0]
    partial = np.empty((R, len(leaves)))
    kernel = jit.compiled(_leaves_of_rows)
    threads.over_ranges(lambda lo, hi: kernel(x, target, leaves, partial, lo, hi), R, n)
    return _state_from(partial, n, weight)


def _state_from(partial: np.ndarray, n: int, weight: float) -> np.ndarray:
    """Each run's ``weight * sum / n`` from its leaf sums ``partial (R, leaves)`` (:func:`_combine`)."""
    state = np.empty(partial.shape[0])
    jit.compiled(_combine)(partial, n, float(weight), state, np.empty((3, 64), dtype=np.int64), np.empty(64))
    return state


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


def _compiled_statistics(x, x_ref, target, band, weight, block, into=None) -> StepStatistics:
    x = np.ascontiguousarray(x, dtype=np.float64)
    R, n = x.shape
    blocks = -(-R // block)
    ok = np.empty(R, dtype=np.bool_)
    adding = into is not None
    if adding:       # the caller's rows (step_statistics checked them), as (1, n) views
        total, squares = into[0][None], into[1][None]
    else:            # every element written by the sweep (each tile's block sums copied in)
        total = np.empty((blocks, n))
        squares = np.empty((blocks, n))
    x_ref = np.ascontiguousarray(x_ref, dtype=np.float64)
    target = np.ascontiguousarray(target, dtype=np.float64)
    tested = band is not None
    band = float(band) if tested else np.inf
    sweep = _kernels()
    leaves, tiles, width = _layout(n)
    partial = np.empty((R, len(leaves)))          # each run's pairwise-sum leaves of (x - target)^2
    # on threads (threads.py): part i sweeps a range of whole tiles (so of states) of every run,
    # its block sums and its own band flags: the same operations in the same order per state as
    # one sweep, so the same bits
    spans = threads.ranges(len(tiles) - 1, min(len(tiles) - 1, threads.parts_for(R, n)))
    flags = [ok] + [np.empty(R, dtype=np.bool_) for _ in range(len(spans) - 1)]

    def part(i: int) -> None:
        lo, hi = spans[i]
        sweep(x, x_ref, target, band, int(block), (flags[i], total, squares, partial), leaves, tiles[lo:hi + 1],
              (np.empty(4 * width), np.empty(width), np.empty(32), np.empty((blocks, width)),
               np.empty((blocks, width))), adding)

    threads.in_parts(part, len(spans))
    for other in flags[1:]:
        ok &= other
    state = _state_from(partial, n, weight)
    return StepStatistics(state, ok if tested else None, None if adding else total, None if adding else squares)


TILE = 2048          # states per tile of the sweep (whole leaves): four runs' squares stay in L1/L2


@functools.lru_cache(maxsize=16)
def _layout(n: int) -> tuple[np.ndarray, np.ndarray, int]:
    """The leaves ``(lo, m)`` of numpy's pairwise sum of ``n`` numbers, left to right, the tiles
    (``tiles[t]:tiles[t + 1]`` are the leaves of tile ``t``, about :data:`TILE` states) and the
    widest tile's states.

    A range of ``m <= 128`` is a leaf; a longer one splits at ``half = m // 2`` rounded down to a
    multiple of 8 (``pairwise_sum`` of numpy's ``umath/loops_utils.h.src``).
    """
    out: list[tuple[int, int]] = []
    todo = [(0, n)]
    while todo:
        lo, m = todo.pop()
        if m <= 128:
            out.append((lo, m))
            continue
        half = m // 2
        half -= half % 8
        todo.append((lo + half, m - half))         # popped after the left half's leaves
        todo.append((lo, half))
    leaves = np.array(out, dtype=np.int64).reshape(-1, 2)
    tiles, width = [0], 0
    for i, (lo, m) in enumerate(out):
        if lo + m - out[tiles[-1]][0] >= TILE or i == len(out) - 1:
            width = max(width, lo + m - out[tiles[-1]][0])
            tiles.append(i + 1)
    tiles = np.array(tiles, dtype=np.int64)
    for a in (leaves, tiles):
        a.setflags(write=False)
    return leaves, tiles, width


def _kernels():
    """The compiled sweep; its helpers compiled first and bound to the names the sweep calls
    (numba resolves a global at compile time and calls only compiled functions)."""
    global _rows4, _row1, _leaf, _leaves4
    if _leaf is _leaf_source:
        _rows4, _row1, _leaf, _leaves4 = (jit.compiled(f) for f in (_rows4_source, _row1_source, _leaf_source,
                                                                   _leaves4_source))
    return jit.compiled(_sweep)


def _rows4_source(x0, x1, x2, x3, x_ref, target, band, total, squares, sq):  # pragma: no cover - compiled by numba
    """Four runs' rows (1-D views of one tile's states) added to the block sums in run order, their
    band tests and their squares ``(x - target)^2`` into ``sq``, interleaved (``sq[4 j + q]``: run
    ``q``'s square at state ``j``, so that :func:`_leaves4_source` adds 32 contiguous values at a
    time). Returns the band failures as bits 0-3 (NaN fails)."""
    bad0 = 0
    bad1 = 0
    bad2 = 0
    bad3 = 0
    for j in range(total.shape[0]):
        t = total[j]
        q = squares[j]
        xr = x_ref[j]
        xn = target[j]
        v0 = x0[j]
        v1 = x1[j]
        v2 = x2[j]
        v3 = x3[j]
        d = v0 - xn
        bad0 |= not ((d <= band) & (d >= -band))
        sq[4 * j] = d * d
        d = v1 - xn
        bad1 |= not ((d <= band) & (d >= -band))
        sq[4 * j + 1] = d * d
        d = v2 - xn
        bad2 |= not ((d <= band) & (d >= -band))
        sq[4 * j + 2] = d * d
        d = v3 - xn
        bad3 |= not ((d <= band) & (d >= -band))
        sq[4 * j + 3] = d * d
        e = v0 - xr
        t += e
        q += e * e
        e = v1 - xr
        t += e
        q += e * e
        e = v2 - xr
        t += e
        q += e * e
        e = v3 - xr
        t += e
        q += e * e
        total[j] = t
        squares[j] = q
    return bad0 | (bad1 << 1) | (bad2 << 2) | (bad3 << 3)


def _row1_source(x0, x_ref, target, band, total, squares, sq):  # pragma: no cover - compiled by numba
    """:func:`_rows4_source` for one run (a block's last rows): its squares into ``sq[j]``."""
    bad = 0
    for j in range(total.shape[0]):
        v = x0[j]
        d = v - target[j]
        bad |= not ((d <= band) & (d >= -band))
        sq[j] = d * d
        e = v - x_ref[j]
        total[j] += e
        squares[j] += e * e
    return bad


def _leaf_source(s, lo, m):  # pragma: no cover - compiled by numba
    """numpy's pairwise_sum leaf (``m <= 128``) of the squares ``s[lo:lo + m]``: 8 interleaved
    partial sums when ``m >= 8``, else one."""
    if m < 8:
        res = 0.0
        for i in range(lo, lo + m):
            res += s[i]
        return res
    r0 = s[lo]
    r1 = s[lo + 1]
    r2 = s[lo + 2]
    r3 = s[lo + 3]
    r4 = s[lo + 4]
    r5 = s[lo + 5]
    r6 = s[lo + 6]
    r7 = s[lo + 7]
    i = lo + 8
    stop = lo + m - m % 8
    while i < stop:
        r0 += s[i]
        r1 += s[i + 1]
        r2 += s[i + 2]
        r3 += s[i + 3]
        r4 += s[i + 4]
        r5 += s[i + 5]
        r6 += s[i + 6]
        r7 += s[i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < lo + m:
        res += s[i]
        i += 1
    return res


def _leaves4_source(sq, lo, m, acc, lanes, partial, g, f):  # pragma: no cover - compiled by numba
    """:func:`_leaf_source` of four runs at once from interleaved squares (``sq[4 j + q]``,
    :func:`_rows4_source`), into ``partial[g + q, f]``: ``acc[4 k + q]`` is run ``q``'s partial
    sum ``k``, so each group of 8 states adds 32 contiguous values to 32 accumulators (a loop
    LLVM vectorizes; ``lanes`` = 32, passed in so that the loop is not unrolled into scalars).
    Every partial sum takes its values in the order :func:`_leaf_source` does."""
    if m < 8:
        for q in range(4):
            res = 0.0
            for i in range(lo, lo + m):
                res += sq[4 * i + q]
            partial[g + q, f] = res
        return
    base = 4 * lo
    for t in range(lanes):
        acc[t] = sq[base + t]
    stop = m - m % 8
    for i in range(8, stop, 8):
        src = sq[base + 4 * i:base + 4 * i + lanes]
        for t in range(lanes):
            acc[t] += src[t]
    for q in range(4):
        res = ((acc[q] + acc[4 + q]) + (acc[8 + q] + acc[12 + q])) + ((acc[16 + q] + acc[20 + q]) + (acc[24 + q] + acc[28 + q]))
        for i in range(stop, m):
            res += sq[base + 4 * i + q]
        partial[g + q, f] = res


_rows4 = _row1 = _leaf = _leaves4 = _leaf_source


def _leaves_of_rows(x, target, leaves, partial, r0, r1):  # pragma: no cover - compiled by numba
    """Rows ``r0..r1-1``: each leaf of ``(x - target)^2``, as numpy's pairwise_sum leaf (8
    interleaved partial sums when ``m >= 8``) into ``partial[r, leaf]``.

    :func:`_leaf_source`'s pattern on the differences themselves, written out: squares into a
    scratch first and then :func:`_leaf_source` of them measured 3x slower (2026-12-21, 20 x 10^6:
    27-31 against 88-107 ms on one thread), the per-leaf loop left scalar."""
    for r in range(r0, r1):
        row = x[r]
        for f in range(leaves.shape[0]):
            lo = leaves[f, 0]
            m = leaves[f, 1]
            if m < 8:
                res = 0.0
                for i in range(lo, lo + m):
                    d = row[i] - target[i]
                    res += d * d
                partial[r, f] = res
                continue
            d = row[lo] - target[lo]
            a0 = d * d
            d = row[lo + 1] - target[lo + 1]
            a1 = d * d
            d = row[lo + 2] - target[lo + 2]
            a2 = d * d
            d = row[lo + 3] - target[lo + 3]
            a3 = d * d
            d = row[lo + 4] - target[lo + 4]
            a4 = d * d
            d = row[lo + 5] - target[lo + 5]
            a5 = d * d
            d = row[lo + 6] - target[lo + 6]
            a6 = d * d
            d = row[lo + 7] - target[lo + 7]
            a7 = d * d
            i = lo + 8
            stop = lo + m - m % 8
            while i < stop:
                d = row[i] - target[i]
                a0 += d * d
                d = row[i + 1] - target[i + 1]
                a1 += d * d
                d = row[i + 2] - target[i + 2]
                a2 += d * d
                d = row[i + 3] - target[i + 3]
                a3 += d * d
                d = row[i + 4] - target[i + 4]
                a4 += d * d
                d = row[i + 5] - target[i + 5]
                a5 += d * d
                d = row[i + 6] - target[i + 6]
                a6 += d * d
                d = row[i + 7] - target[i + 7]
                a7 += d * d
                i += 8
            res = ((a0 + a1) + (a2 + a3)) + ((a4 + a5) + (a6 + a7))
            while i < lo + m:
                d = row[i] - target[i]
                res += d * d
                i += 1
            partial[r, f] = res


def _sweep(x, x_ref, target, band, block, out, leaves, tiles, scratch, adding):  # pragma: no cover - compiled by numba
    """The compiled sweep of the tiles ``tiles[0]:tiles[-1]`` (leaf indices, :func:`_layout`) of
    every run: per tile and four runs at a time, the band test, block sums and squares of the
    tile's states, then those runs' leaf sums from the squares. ``out``: ``(ok, total, squares,
    partial)`` (``ok``: the band test over these states only; ``partial[r, leaf]``: the leaf
    sums :func:`_combine` adds up); ``scratch``: ``(sq4 (4 width,), sq1 (width,), acc (32,),
    ts (blocks, width), qs (blocks, width))``, the squares of four runs interleaved, of one run,
    the four runs' partial sums and the tile's block sums (from 0, as numpy's sum). At the
    tile's end its block sums are copied into ``total[b]``, ``squares[b]`` or, ``adding``, added
    into ``total[0]``, ``squares[0]`` block after block."""
    ok, total, squares, partial = out
    sq4, sq1, acc, ts, qs = scratch
    R = x.shape[0]
    for r in range(R):
        ok[r] = True
    # Tile by tile (its block sums, target and nominal stay in cache while every run's tile is
    # read once); within a tile, the rows of a block in groups of four: each group adds its rows
    # to the block sums one after another (run order, numpy's sequential sum(axis=0)).
    for t in range(tiles.shape[0] - 1):
        f0 = tiles[t]
        f1 = tiles[t + 1]
        c0 = leaves[f0, 0]
        c1 = leaves[f1 - 1, 0] + leaves[f1 - 1, 1]
        ref = x_ref[c0:c1]
        tgt = target[c0:c1]
        w = c1 - c0
        for b in range(ts.shape[0]):
            tz = ts[b]
            qz = qs[b]
            for i in range(w):
                tz[i] = 0.0
                qz[i] = 0.0
        g = 0
        while g < R:
            b = g // block
            rows = min(4, R - g, (b + 1) * block - g)
            tb = ts[b, 0:w]
            qb = qs[b, 0:w]
            if rows == 4:
                bad = _rows4(x[g, c0:c1], x[g + 1, c0:c1], x[g + 2, c0:c1], x[g + 3, c0:c1], ref, tgt, band, tb, qb, sq4)
                for f in range(f0, f1):
                    _leaves4(sq4, leaves[f, 0] - c0, leaves[f, 1], acc, 32, partial, g, f)
            else:
                bad = 0
                for r in range(rows):
                    bad |= _row1(x[g + r, c0:c1], ref, tgt, band, tb, qb, sq1) << r
                    for f in range(f0, f1):
                        partial[g + r, f] = _leaf(sq1, leaves[f, 0] - c0, leaves[f, 1])
            for r in range(rows):
                if (bad >> r) & 1:
                    ok[g + r] = False
            g += rows
        for b in range(ts.shape[0]):
            tb = ts[b, 0:w]
            qb = qs[b, 0:w]
            if adding:
                to = total[0, c0:c1]
                qo = squares[0, c0:c1]
                for i in range(w):
                    to[i] += tb[i]
                    qo[i] += qb[i]
            else:
                to = total[b, c0:c1]
                qo = squares[b, c0:c1]
                for i in range(w):
                    to[i] = tb[i]
                    qo[i] = qb[i]


def _combine(partial, n, weight, state, stack, values):  # pragma: no cover - compiled by numba
    """Each run's state term ``weight * sum / n`` from its leaf sums, added up as numpy's
    recursive pairwise_sum adds them: an explicit post-order walk (leaves come left to right, as
    :func:`_leaves` lists them); ``stack`` rows are ``(lo, m, phase)``, ``values`` holds a node's
    finished left half."""
    for r in range(partial.shape[0]):
        top = 0
        stack[0, 0] = 0
        stack[1, 0] = n
        stack[2, 0] = 0
        leaf = 0
        ret = 0.0
        while top >= 0:
            lo = stack[0, top]
            m = stack[1, top]
            if m <= 128:
                ret = partial[r, leaf]
                leaf += 1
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
