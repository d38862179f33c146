"""The task's rate weight in the LQ designs: the state augmented with the last applied move.

The task charges ``(u_k - u_{k-1})' R_d (u_k - u_{k-1})`` for ``k >= 1`` (:class:`~soc_cli.numerics.cost.TaskCost`).
About the nominal that is ``(du_k - du_{k-1})' R_d (du_k - du_{k-1})`` plus terms linear in the
deviations (which an LQ design about an optimal nominal leaves out, as it does the state term's).
With the state ``xi_k = [da_k; p_k]``, ``p_k = du_{k-1}`` (``p_0 = 0``: no move before the
first), the problem is an ordinary LQ problem with a cross term::

    xi_{k+1} = [A_k 0; 0 0] xi_k + [B_k; I] du_k
    stage    = xi' [Q_k 0; 0 D_k] xi + du' (R_k + D_k) du + 2 xi' [M_k; -D_k] du

with ``D_k = R_d`` for ``k >= 1`` and ``D_0 = 0``, and the terminal weight ``[Q_N 0; 0 0]``.
Its gains ``[L_k  L_u,k]`` act on the estimate and on the move applied last:
``du_k = -L_k da_hat_k - L_u,k du_{k-1}`` (``L_u,0 = 0``). The cost-to-go ``S_aug`` is kept as
its ``da`` block ``S`` (N+1, r, r) and the columns of ``p``, ``S_u`` (N+1, r + n_u, n_u).
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from .lqg import lqr_gains

__all__ = ["augment", "rate_lqr_gains", "augmented_cost_to_go"]


def _per_step(X: np.ndarray, N: int) -> np.ndarray:
    X = np.asarray(X, float)
    return np.broadcast_to(X, (N,) + X.shape[-2:]) if X.ndim == 2 else X


def augment(A: np.ndarray, B: np.ndarray, Q, R: np.ndarray, Q_N: np.ndarray, M: np.ndarray | None,
            R_d: np.ndarray):
    """The LQ problem on ``xi = [da; du_{k-1}]`` (module docstring).

    Parameters
    ----------
    A : (N, r, r); B : (N, r, n_u)
    Q : (N, r, r) or (r, r), or a function ``k -> (r, r)`` (returned as a function)
    R : (N, n_u, n_u) or (n_u, n_u); Q_N : (r, r); M : (N, r, n_u), (r, n_u) or None
    R_d : (n_u, n_u) the rate weight

    Returns
    -------
    A_a (N, r+n_u, r+n_u), B_a (N, r+n_u, n_u), Q_a (N, r+n_u, r+n_u) or a function,
    R_a (N, n_u, n_u), Q_N_a (r+n_u, r+n_u), M_a (N, r+n_u, n_u)
    """
    A, B = np.asarray(A, float), np.asarray(B, float)
    N, r, n_u = B.shape
    n = r + n_u
    D = np.broadcast_to(np.asarray(R_d, float), (N, n_u, n_u)).copy()
    D[0] = 0.0                                      # no move before the first: no rate term at k = 0
    A_a = np.zeros((N, n, n))
    A_a[:, :r, :r] = A
    B_a = np.zeros((N, n, n_u))
    B_a[:, :r] = B
    B_a[:, r:] = np.eye(n_u)
    R_a = _per_step(R, N) + D
    M_a = np.zeros((N, n, n_u))
    if M is not None:
        M_a[:, :r] = _per_step(M, N)
    M_a[:, r:] = -D
    Q_N_a = np.zeros((n, n))
    Q_N_a[:r, :r] = Q_N

    def lift(Q_k: np.ndarray, k: int) -> np.ndarray:
        out = np.zeros((n, n))
        out[:r, :r] = Q_k
        out[r:, r:] = D[k]
        return out

    if callable(Q):
        Q_a: np.ndarray | Callable[[int], np.ndarray] = lambda k: lift(Q(k), k)
    else:
        Q = _per_step(Q, N)
        Q_a = np.zeros((N, n, n))
        Q_a[:, :r, :r] = Q
        Q_a[:, r:, r:] = D
    return A_a, B_a, Q_a, R_a, Q_N_a, M_a


def rate_lqr_gains(A: np.ndarray, B: np.ndarray, Q, R: np.ndarray, Q_N: np.ndarray, M: np.ndarray | None,
                   R_d: np.ndarray, keep: bool = True, progress: Callable[[int], None] | None = None):
    """Time-varying LQR gains of the task with a rate weight (module docstring), by
    :func:`~soc_cli.numerics.control.lqg.lqr_gains` on the augmented problem.

    Minimizes ``sum_{k<N} (da_k' Q_k da_k + du_k' R_k du_k + 2 da_k' M_k du_k)
    + sum_{1<=k<N} (du_k - du_{k-1})' R_d (du_k - du_{k-1}) + da_N' Q_N da_N``.

    Returns
    -------
    L : (N, n_u, r)
        Gains on the state estimate.
    L_u : (N, n_u, n_u)
        Gains on the move applied last: ``du_k = -L_k da_k - L_u,k du_{k-1}`` (``L_u[0] = 0``).
    S : (N+1, r, r) or None
        The augmented cost-to-go's ``da`` block (None with ``keep=False``).
    S_u : (N+1, r+n_u, n_u) or None
        Its columns of ``du_{k-1}``.
    """
    r = np.shape(B)[1]
    L_a, S_a = lqr_gains(*augment(A, B, Q, R, Q_N, M, R_d), keep=keep, progress=progress)
    L, L_u = np.ascontiguousarray(L_a[:, :, :r]), np.ascontiguousarray(L_a[:, :, r:])
    if S_a is None:
        return L, L_u, None, None
    return L, L_u, np.ascontiguousarray(S_a[:, :r, :r]), np.ascontiguousarray(S_a[:, :, r:])


def augmented_cost_to_go(S: np.ndarray, S_u: np.ndarray) -> np.ndarray:
    """``S_aug (N+1, r+n_u, r+n_u)`` from its blocks (:func:`rate_lqr_gains`)."""
    r = S.shape[1]
    n = S_u.shape[1]
    out = np.empty((S.shape[0], n, n))
    out[:, :r, :r] = S
    out[:, :, r:] = S_u
    out[:, r:, :r] = np.swapaxes(S_u[:, :r], 1, 2)
    return out
