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
                        max_rollouts: int = 100_000) -> MarkovExperiments:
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
        (each chunk carries the nominal along, so results do not depend on the chunking).
    """
    N, n_u = u.shape
    if K < N:
        raise ValueError(f"impulse_experiments: K = {K} must be >= N = {N}")
    u_ext = np.concatenate([u, np.repeat(u[-1:], K - N, axis=0)])
    signs = (1.0, -1.0) if central else (1.0,)
    # Experiments ordered by impulse time: (j, i, sign).
    jj, ii, ss = (a.ravel() for a in np.meshgrid(np.arange(N), np.arange(n_u), np.arange(len(signs)), indexing="ij"))
    sign = np.asarray(signs)[ss]
    E = jj.size
    n_y = model.n_y
    markov = np.zeros((K + 1, N, n_y, n_u))
    y_nom = None
    steps = 0
    chunk = max(1, max_rollouts - 1)
    for lo in range(0, E, chunk):
        sel = np.arange(lo, min(E, lo + chunk))
        start = jj[sel]
        X = np.empty((1 + sel.size, x0.shape[0]))
        X[0] = x0
        Y0 = np.empty((K + 1, n_y))
        Y0[0] = model.observe(X[:1])[0]
        resp = np.zeros((K + 1, sel.size, n_y))   # y_k of each experiment (valid for k > j)
        active = 1
        for k in range(K):
            joining = 1 + int(np.searchsorted(start, k, side="right"))
            if joining > active:
                X[active:joining] = X[0]
                active = joining
            U = np.repeat(u_ext[k][None], active, axis=0)
            kicked = np.flatnonzero(start[: active - 1] == k)
            U[1 + kicked, ii[sel[kicked]]] += sign[sel[kicked]] * eps
            X[:active] = model.step(X[:active], U, k)
            steps += active
            Y = model.observe(X[:active])
            Y0[k + 1] = Y[0]
            resp[k + 1, : active - 1] = Y[1:]
        if y_nom is None:
            y_nom = Y0
        # h_{k,j}[:, i] for k > j: difference against the nominal (or the mirror experiment).
        for s_idx, s in enumerate(signs):
            mine = ss[sel] == s_idx
            if not mine.any():
                continue
            cols = np.flatnonzero(mine)
            ks = np.arange(K + 1)[:, None]
            later = ks > start[cols][None, :]                  # (K+1, e)
            d = (resp[:, cols] - Y0[:, None, :]) * later[..., None]
            markov[:, start[cols], :, ii[sel[cols]]] += np.moveaxis(d, 1, 0) * (s / (eps * len(signs)))
    return MarkovExperiments(markov, y_nom, steps)
