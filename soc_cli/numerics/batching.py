"""Batches of rows: stepping rollouts in blocks of rows (one helper for the stages and the
models), and the row products whose bits do not depend on the batch a row is in."""

from __future__ import annotations

from typing import Callable

import numpy as np

__all__ = ["in_row_blocks", "rows_times", "rows_times_at", "TILE"]


def in_row_blocks(step: Callable[[np.ndarray, np.ndarray, int], np.ndarray], X: np.ndarray, U: np.ndarray,
                  k: int, max_rows: int) -> np.ndarray:
    """``step(X, U, k)`` for ``X (B, n_x)``, ``U (B, n_u)``, in calls of at most ``max_rows`` rows.

    For a step whose rows are independent (every black box here), the result is the same as one
    call; only the size of its temporaries changes.
    """
    B = X.shape[0]
    if B <= max_rows:
        return step(X, U, k)
    out = np.empty_like(X)
    for lo in range(0, B, max_rows):
        out[lo:lo + max_rows] = step(X[lo:lo + max_rows], U[lo:lo + max_rows], k)
    return out


TILE = 50  # rows per BLAS call in rows_times (the Monte Carlo's batches are multiples of it)


def rows_times(X: np.ndarray, M: np.ndarray) -> np.ndarray:
    """``X M'`` for a batch of rows ``X (R, c)`` and ``M (d, c)``: ``(R, d)``, batch-invariant.

    BLAS picks its kernels by matrix size, so one product over all ``R`` rows could give a row
    other bits in another batch. Here the rows go through BLAS in tiles of :data:`TILE` (the
    last one zero-padded), every tile one product of the same shape, so a row's bits depend only
    on its position within its tile; runs batched in multiples of ``TILE`` (the Monte Carlo's
    blocks) keep their bits whatever the batch size. 5x faster than einsum's loops at c = 100.
    """
    R, c = X.shape
    pad = (-R) % TILE
    if pad:
        X = np.concatenate([X, np.zeros((pad, c))])
    return (X.reshape(-1, TILE, c) @ M.T).reshape(-1, M.shape[0])[:R]


def rows_times_at(X: np.ndarray, idx: np.ndarray, M: np.ndarray) -> np.ndarray:
    """``rows_times`` of rows ``X (m, c)`` that sit at rows ``idx (m,)`` (ascending) of a batch.

    The rows go through BLAS at their positions within their :data:`TILE`-row tiles of the
    batch (the other rows of a tile zero), so each gets the bits it gets in the whole batch.
    """
    tile = idx // TILE
    first = np.ones(idx.size, dtype=bool)
    first[1:] = tile[1:] != tile[:-1]
    pos = (np.cumsum(first) - 1) * TILE + idx % TILE
    buf = np.zeros((pos[-1] // TILE + 1) * TILE * X.shape[1]).reshape(-1, X.shape[1])
    buf[pos] = X
    return rows_times(buf, M)[pos]
