"""Jacobians of a black box along a trajectory, by central finite differences.

For the ``oracle`` baseline only: it forms ``n_x x n_x`` matrices, so it is meant for small
``n_x`` (the evaluate stage refuses it above a state limit).
"""

from __future__ import annotations

from typing import Callable

import numpy as np

__all__ = ["jacobians", "performance_jacobians"]


def jacobians(model, x: np.ndarray, u: np.ndarray, rel_step: float = 1e-6,
              progress: Callable[[int], None] | None = None, n_w: int = 0) -> tuple:
    """``A_k = df/dx``, ``B_k = df/du`` at ``(x_k, u_k)`` and ``C_k = dh/dx`` at ``x_k``; with
    ``n_w`` disturbance channels also ``B_w,k = df/dw`` at ``w = 0`` (the ``2 n_w`` rows
    ``w = +-eps e_i`` ride in the same ``step`` call, every other row with ``w = 0``).

    Parameters
    ----------
    model : black box with ``step`` and ``observe``
    x : (N+1, n_x) trajectory; ``u`` : (N, n_u) controls
    rel_step : float
        Perturbation ``eps = rel_step * max(1, max|x|)`` (central differences: O(eps^2)).
    progress : callable ``(k)`` or None
        Called after each time step (``2 (n_x + n_u)`` rollout-steps each).

    Returns
    -------
    A (N, n_x, n_x), B (N, n_x, n_u), C (N+1, n_y, n_x), model_steps; and B_w (N, n_x, n_w)
    after B when ``n_w`` > 0: ``A, B, B_w, C, model_steps``
    """
    N, n_u = u.shape
    n_x = x.shape[1]
    eps = rel_step * max(1.0, float(np.abs(x).max()))
    I_x = np.eye(n_x) * eps
    I_u = np.eye(n_u) * eps
    A = np.empty((N, n_x, n_x))
    B = np.empty((N, n_x, n_u))
    B_w = np.empty((N, n_x, n_w)) if n_w else None
    I_w = np.eye(n_w) * eps
    C = np.empty((N + 1, model.n_y, n_x))
    steps = 0
    for k in range(N + 1):
        xs = np.concatenate([x[k] + I_x, x[k] - I_x])
        C[k] = ((model.observe(xs[:n_x]) - model.observe(xs[n_x:])) / (2 * eps)).T
        if k == N:
            break
        X = np.concatenate([xs, np.repeat(x[k][None], 2 * (n_u + n_w), axis=0)])
        U = np.concatenate([np.repeat(u[k][None], 2 * n_x, axis=0), u[k] + I_u, u[k] - I_u,
                            np.repeat(u[k][None], 2 * n_w, axis=0)])
        if n_w:
            Wd = np.zeros((X.shape[0], n_w))
            Wd[2 * (n_x + n_u):] = np.concatenate([I_w, -I_w])
            F = model.step(X, U, k, Wd)
        else:
            F = model.step(X, U, k)
        steps += X.shape[0]
        A[k] = ((F[:n_x] - F[n_x:2 * n_x]) / (2 * eps)).T
        B[k] = ((F[2 * n_x:2 * n_x + n_u] - F[2 * n_x + n_u:2 * (n_x + n_u)]) / (2 * eps)).T
        if n_w:
            o = 2 * (n_x + n_u)
            B_w[k] = ((F[o:o + n_w] - F[o + n_w:]) / (2 * eps)).T
        if progress is not None:
            progress(k + 1)
    if progress is not None:
        progress(N + 1)
    return (A, B, B_w, C, steps) if n_w else (A, B, C, steps)


def performance_jacobians(model, x: np.ndarray, u: np.ndarray, rel_step: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """``C_1,k = dz/dx`` and ``D_12,k = dz/du`` of ``z = performance(x, u)`` at ``(x_k, u_k)``,
    ``k < N``, by central differences of the step :func:`jacobians` takes.

    Returns
    -------
    C1 (N, n_z, n_x), D12 (N, n_z, n_u)
    """
    N, n_u = u.shape
    n_x = x.shape[1]
    eps = rel_step * max(1.0, float(np.abs(x).max()))
    I_x = np.eye(n_x) * eps
    I_u = np.eye(n_u) * eps
    C1 = np.empty((N, model.n_z, n_x))
    D12 = np.empty((N, model.n_z, n_u))
    for k in range(N):
        X = np.concatenate([x[k] + I_x, x[k] - I_x, np.repeat(x[k][None], 2 * n_u, axis=0)])
        U = np.concatenate([np.repeat(u[k][None], 2 * n_x, axis=0), u[k] + I_u, u[k] - I_u])
        Z = model.performance(X, U)
        C1[k] = ((Z[:n_x] - Z[n_x:2 * n_x]) / (2 * eps)).T
        D12[k] = ((Z[2 * n_x:2 * n_x + n_u] - Z[2 * n_x + n_u:]) / (2 * eps)).T
    return C1, D12
