"""Stepping a batch of rollouts in blocks of rows (one helper for the stages and the models)."""

from __future__ import annotations

from typing import Callable

import numpy as np

__all__ = ["in_row_blocks"]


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
