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

The experiments can also report their state deviations (``on_states``): the POD snapshots of
the performance outputs, and, with :class:`StateProjection`, the generalized Markov parameters
of ``z_k = U' (x_k - xbar_k)`` for a basis ``U`` (DESIGN.md, ``identify.performance_outputs``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from .pod import OVERSAMPLE, SKETCH_KEY, PODBasis, RangeSketch, ritz_pod

__all__ = ["MarkovExperiments", "PerformanceExperiments", "StateProjection", "impulse_experiments",
           "performance_experiments"]

# on_states(k, j, i, D): at output time k, the experiments with impulses at times j (b,) on
# channels i (b,) report D (b, n_x) = sign (x_k - xbar_k) / eps, their one-sided estimates of
# dx_k / du_j[:, i] (xbar: the nominal of their chunk, as for the outputs).
StateSink = Callable[[int, np.ndarray, np.ndarray, np.ndarray], None]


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
                        max_rollouts: int = 100_000, max_lag: int | None = None,
                        on_states: StateSink | None = None, executor=None) -> MarkovExperiments:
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
    on_states : callable or None
        ``on_states(k, j, i, D)`` after every step, for the experiments measured at output
        time ``k``: impulse times ``j`` (b,), channels ``i`` (b,) and their state deviations
        ``D = sign (x_k - xbar_k) / eps`` (b, n_x) (central: each sign reports its own; their
        mean is the central estimate). None (default): states are not reported.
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
    # Tasks of experiments (one in-process, or as the executor cuts them; with a stateful sink
    # on_states, one), each run in chunks of at most max_rollouts - 1 (the bits do not depend on
    # the cut: every experiment has its own columns of markov)
    tasks = [(0, E)] if executor is None or on_states is not None else executor.split(
        E, steps=max(1, int(np.mean(last - jj))), multiple=1)
    chunks = [[np.arange(c, min(hi, c + chunk)) for c in range(lo, hi, chunk)] for lo, hi in tasks]

    # The nominal alone, once: its outputs, and its state where each chunk starts.
    starts = {int(jj[sel[0]]) for task in chunks for sel in task}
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

    plan = _Plan(u_ext, jj, ii, ss, sign, last, len(signs), eps, K, n_y, x_at)
    markov = np.zeros((K + 1, N, n_y, n_u))
    if len(chunks) == 1:
        parts = [_run_chunks(model, plan, chunks[0], on_states)]
    else:
        parts = executor.map(_experiment_task, chunks, shared=plan)
    for part in parts:                      # in task order: the additions of one process
        for sel, contributions, s_steps in part:
            steps += s_steps
            start = jj[sel]
            for cols, d, s in contributions:
                markov[:, start[cols], :, ii[sel[cols]]] += np.moveaxis(d, 1, 0) * (s / (eps * len(signs)))
    return MarkovExperiments(markov, y_nom, steps)


@dataclass(frozen=True)
class _Plan:
    """What every chunk of experiments shares (sent once to each worker)."""

    u_ext: np.ndarray
    jj: np.ndarray
    ii: np.ndarray
    ss: np.ndarray
    sign: np.ndarray
    last: np.ndarray
    n_signs: int
    eps: float
    K: int
    n_y: int
    x_at: dict


def _experiment_task(model, plan: _Plan, chunks: list) -> list:
    """A worker's task: its chunks of experiments (no state sink)."""
    return _run_chunks(model, plan, chunks, None)


def _run_chunks(model, plan: _Plan, chunks: list, on_states) -> list:
    """Each chunk ``sel`` (experiment indices, by impulse time): ``(sel, [(cols, d, sign)], steps)``
    with ``d (K+1, len(cols), n_y)`` the measured output differences of its experiments."""
    jj, ii, ss, sign, last, K, eps = plan.jj, plan.ii, plan.ss, plan.sign, plan.last, plan.K, plan.eps
    out = []
    for sel in chunks:
        start, stop = jj[sel], last[sel]
        k0, k1 = int(start[0]), int(stop.max())
        X = np.empty((1 + sel.size, plan.x_at[k0].shape[0]))
        X[0] = plan.x_at[k0]
        Y0 = np.zeros((K + 1, plan.n_y))
        resp = np.zeros((K + 1, sel.size, plan.n_y))   # y_k of each experiment (valid for j < k <= last)
        first, active = 0, 0                      # experiments first..active-1 are running
        steps = 0
        for k in range(k0, k1):
            active = int(np.searchsorted(start, k, side="right"))
            X[1 + first:1 + active][start[first:active] == k] = X[0]
            while first < active and stop[first] <= k:   # done: its last output was at stop <= k
                first += 1
            rows = np.concatenate([[0], np.arange(1 + first, 1 + active)])
            U = np.repeat(plan.u_ext[k][None], rows.size, axis=0)
            kicked = first + np.flatnonzero(start[first:active] == k)
            U[1 + kicked - first, ii[sel[kicked]]] += sign[sel[kicked]] * eps
            Xk = model.step(X[rows], U, k)
            steps += rows.size
            X[rows] = Xk
            Y = model.observe(Xk)
            Y0[k + 1] = Y[0]
            resp[k + 1, first:active] = Y[1:]
            if on_states is not None:
                e = sel[first:active]
                on_states(k + 1, jj[e], ii[e], (Xk[1:] - Xk[0]) * (sign[e] / eps)[:, None])
        # h_{k,j}[:, i] for j < k <= last: difference against this chunk's own nominal (or the
        # mirror experiment).
        ks = np.arange(K + 1)[:, None]
        measured = (ks > start[None, :]) & (ks <= stop[None, :]) & (ks <= k1)   # (K+1, e)
        contributions = []
        for s_idx in range(plan.n_signs):
            cols = np.flatnonzero(ss[sel] == s_idx)
            if cols.size:
                d = (resp[:, cols] - Y0[:, None, :]) * measured[:, cols, None]
                contributions.append((cols, d, (1.0, -1.0)[s_idx]))
        out.append((sel, contributions, steps))
    return out


class StateProjection:
    """Generalized Markov parameters of ``z_k = U' (x_k - xbar_k)``, as an ``on_states`` sink.

    ``markov[k, j] = U' dx_k / du_j`` (K+1, N, r_z, n_u), measured on the same entries as the
    outputs' (zero for ``j >= k`` and beyond ``max_lag``); with ``central`` the two signs'
    reports are averaged. ``energy`` is ``sum ||dx_k / du_j[:, i]||^2`` over the snapshots
    (central: the mean of the two signs' energies, an upper bound on the central estimates').

    Parameters
    ----------
    U : (n_x, r_z) array
        The basis (orthonormal for POD coefficients; any matrix works).
    K, N, n_u : int
        Last output time, horizon and inputs of the experiments.
    central : bool
        Whether the experiments use central differences.
    """

    def __init__(self, U: np.ndarray, K: int, N: int, n_u: int, central: bool = False) -> None:
        self.U = np.asarray(U, dtype=float)
        if self.U.ndim != 2:
            raise ValueError(f"StateProjection: U must have shape (n_x, r_z), found {self.U.shape}")
        # Stored (K+1, N, n_u, r_z): one snapshot's coordinates are contiguous.
        self._z = np.zeros((K + 1, N, n_u, self.U.shape[1]))
        self._central = central
        self.energy = 0.0

    @property
    def markov(self) -> np.ndarray:
        """(K+1, N, r_z, n_u) view."""
        return np.moveaxis(self._z, 3, 2)

    def snapshots(self) -> np.ndarray:
        """The measured snapshots' coordinates ``U' dx_k / du_j[:, i]``, ``(M, r_z)`` (zero rows,
        the unmeasured entries, left out)."""
        P = self._z.reshape(-1, self._z.shape[-1])
        return P[np.any(P != 0, axis=1)]

    def rotated(self, V: np.ndarray) -> np.ndarray:
        """The Markov parameters of ``V' z``, ``(K+1, N, V.shape[1], n_u)`` (contiguous)."""
        return np.ascontiguousarray(np.moveaxis(np.tensordot(self._z, V, axes=([3], [0])), 3, 2))

    def __call__(self, k: int, j: np.ndarray, i: np.ndarray, D: np.ndarray) -> None:
        share = 0.5 if self._central else 1.0
        Z = (D @ self.U) * share
        self.energy += share * float(np.einsum("ij,ij->", D, D))
        if self._central:   # both signs of one (j, i) arrive in the same call
            np.add.at(self._z, (k, j, i), Z)
        else:
            self._z[k, j, i] += Z


@dataclass
class PerformanceExperiments:
    """Result of :func:`performance_experiments`: the outputs' experiments and the POD outputs'.

    Attributes
    ----------
    outputs : MarkovExperiments
        As from :func:`impulse_experiments` (``model_steps`` counts both passes).
    markov_z : (K+1, N, r_z, n_u) array
        Generalized Markov parameters of ``z_k = U' (x_k - xbar_k)``.
    pod : PODBasis
        ``U = pod.U`` (n_x, r_z), its singular values and energy shares.
    """

    outputs: MarkovExperiments
    markov_z: np.ndarray
    pod: PODBasis


def performance_experiments(model, x0: np.ndarray, u: np.ndarray, eps: float, K: int, modes: int,
                            oversample: int = OVERSAMPLE, key: int = SKETCH_KEY, central: bool = False,
                            max_rollouts: int = 100_000, max_lag: int | None = None) -> PerformanceExperiments:
    """The impulse experiments twice: the POD of their state deviations, then its coefficients.

    Pass 1 is :func:`impulse_experiments` with a :class:`~.pod.RangeSketch` of the snapshots
    ``(x_k^{(j,i)} - xbar_k) / eps`` (every measured ``k, j, i``); pass 2 replays the same
    experiments and projects each snapshot on the sketch's basis ``Q`` (:class:`StateProjection`);
    the Rayleigh-Ritz step (:func:`~.pod.ritz_pod`) turns those coordinates into the POD modes
    ``U = Q V`` and the generalized Markov parameters of ``z = U' dx``, ``V' Q' dx / eps``: exact
    projections, so ``markov_z`` carries only the experiments' own round-off. Costs twice the
    experiments' model steps. Parameters as :func:`impulse_experiments`, plus ``modes`` (r_z),
    the sketch's ``oversample`` columns and its ``key``.
    """
    N, n_u = u.shape
    sketch = RangeSketch(model.n_x, modes + oversample, key)
    first = impulse_experiments(model, x0, u, eps, K, central=central, max_rollouts=max_rollouts,
                                max_lag=max_lag, on_states=sketch)
    Q = sketch.basis()
    del sketch   # its n_x x l sketch: Q alone is kept through pass 2
    proj = StateProjection(Q, K, N, n_u, central)
    second = impulse_experiments(model, x0, u, eps, K, central=central, max_rollouts=max_rollouts,
                                 max_lag=max_lag, on_states=proj)
    pod = ritz_pod(Q, proj.snapshots(), modes, proj.energy)
    markov_z = proj.rotated(pod.V)
    outputs = MarkovExperiments(first.markov, first.y_nominal, first.model_steps + second.model_steps)
    return PerformanceExperiments(outputs, markov_z, pod)
