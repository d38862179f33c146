"""Generalized Markov parameters from impulse experiments (paper eqs. (noise_free_input),
(noise_free_output), (gmarkov)).

Noise-free rollouts from the initial mean under ``u_nominal + du``, one impulse of size
``eps`` per input channel per time step (``N n_u`` experiments, the paper's ``M = N`` per
channel). With unit impulses the least-squares problem (gmarkov) is diagonal, so
``h_{k,j}[:, i] = (y_k^{(j,i)} - ybar_k) / eps`` exactly (central: ``(y^+ - y^-) / (2 eps)``).

An experiment with its impulse at ``j`` equals the nominal before ``j``: it joins the batch at
``j`` with a copy of the nominal state, so the experiments cost ``n_u sum_j (K - j)`` state-steps
instead of ``n_u N K``. The rollouts run ``K = N + p - 1`` steps, past the horizon with the
last control held, so that the Hankel matrices near ``k = N`` are complete.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["MarkovExperiments", "impulse_experiments"]


@dataclass
class MarkovExperiments:
    """Result of :func:`impulse_experiments`.

    Attributes
    ----------
    markov : (K+1, N, n_y, n_u) array
        ``markov[k, j] = h_{k,j}`` for ``j < k``; zero for ``j >= k``.
    y_nominal : (K+1, n_y) array
        Noise-free nominal outputs (the reference of the differences).
    model_steps : int
    """

    markov: np.ndarray
    y_nominal: np.ndarray
    model_steps: int


def impulse_experiments(model, x0: np.ndarray, u: np.ndarray, eps: float, K: int, central: bool = False,
                        max_rollouts: int = 100_000, max_lag: int | None = None) -> MarkovExperiments:
    """Run the impulse experiments around a nominal control.

    Parameters
    ----------
    model : black box with ``step`` and ``observe``
    x0 : (n_x,) array
        Initial state of the nominal.
    u : (N, n_u) array
        Nominal control; held at ``u[N-1]`` for ``k >= N``.
    eps : float
        Impulse size.
    K : int
        Last output time (``K >= N``).
    central : bool
        Central differences (twice the experiments, second-order accurate).
    max_rollouts : int
        Largest batch of one ``step`` call; the experiments are run in chunks of this size
        (each chunk carries the nominal along from the chunk's first impulse time, restarted
        from the nominal's own state there, so results do not depend on the chunking).
    max_lag : int or None
        Measure lags ``k - j - 1 <= max_lag`` only: each experiment runs ``max_lag + 1``
        steps past its impulse (``markov[k, j]`` stays zero beyond). None: every lag up to K.
    """
    N, n_u = u.shape
    if K < N:
        raise ValueError(f"impulse_experiments: K = {K} must be >= N = {N}")
    if max_lag is not None and max_lag < 0:
        raise ValueError(f"impulse_experiments: max_lag must be >= 0, found {max_lag}")
    u_ext = np.concatenate([u, np.repeat(u[-1:], K - N, axis=0)])
    signs = (1.0, -1.0) if central else (1.0,)
    # Experiments ordered by impulse time: (j, i, sign).
    jj, ii, ss = (a.ravel() for a in np.meshgrid(np.arange(N), np.arange(n_u), np.arange(len(signs)), indexing="ij"))
    sign = np.asarray(signs)[ss]
    E = jj.size
    n_y = model.n_y
    last = np.minimum(jj + 1 + (K if max_lag is None else max_lag), K)   # last output time of each
    chunk = max(1, max_rollouts - 1)
    chunks = [np.arange(lo, min(E, lo + chunk)) for lo in range(0, E, chunk)]

    # The nominal alone, once: its outputs, and its state where each chunk starts.
    starts = {int(jj[sel[0]]) for sel in chunks}
    x_at: dict[int, np.ndarray] = {}
    y_nom = np.empty((K + 1, n_y))
    x = x0[None].copy()
    y_nom[0] = model.observe(x)[0]
    steps = 0
    for k in range(K):
        if k in starts:
            x_at[k] = x[0].copy()
        x = model.step(x, u_ext[k][None], k)
        steps += 1
        y_nom[k + 1] = model.observe(x)[0]

    markov = np.zeros((K + 1, N, n_y, n_u))
    for sel in chunks:
        start, stop = jj[sel], last[sel]
        k0, k1 = int(start[0]), int(stop.max())
        X = np.empty((1 + sel.size, x0.shape[0]))
        X[0] = x_at[k0]
        Y0 = np.zeros((K + 1, n_y))
        resp = np.zeros((K + 1, sel.size, n_y))   # y_k of each experiment (valid for j < k <= last)
        first, active = 0, 0                      # experiments first..active-1 are running
        for k in range(k0, k1):
            active = int(np.searchsorted(start, k, side="right"))
            X[1 + first:1 + active][start[first:active] == k] = X[0]
            while first < active and stop[first] <= k:   # done: its last output was at stop <= k
                first += 1
            rows = np.concatenate([[0], np.arange(1 + first, 1 + active)])
            U = np.repeat(u_ext[k][None], rows.size, axis=0)
            kicked = first + np.flatnonzero(start[first:active] == k)
            U[1 + kicked - first, ii[sel[kicked]]] += sign[sel[kicked]] * eps
            Xk = model.step(X[rows], U, k)
            steps += rows.size
            X[rows] = Xk
            Y = model.observe(Xk)
            Y0[k + 1] = Y[0]
            resp[k + 1, first:active] = Y[1:]
        # h_{k,j}[:, i] for j < k <= last: difference against this chunk's own nominal (or the
        # mirror experiment).
        ks = np.arange(K + 1)[:, None]
        measured = (ks > start[None, :]) & (ks <= stop[None, :]) & (ks <= k1)   # (K+1, e)
        for s_idx, s in enumerate(signs):
            cols = np.flatnonzero(ss[sel] == s_idx)
            if not cols.size:
                continue
            d = (resp[:, cols] - Y0[:, None, :]) * measured[:, cols, None]
            markov[:, start[cols], :, ii[sel[cols]]] += np.moveaxis(d, 1, 0) * (s / (eps * len(signs)))
    return MarkovExperiments(markov, y_nom, steps)
