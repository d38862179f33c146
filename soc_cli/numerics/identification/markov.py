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
of ``z_k = U' (x_k - xbar_k)`` for a basis ``U`` (docs/design.md, "Performance outputs").

A *j-block* is the ``n_u n_signs`` experiments of one impulse time ``j`` (consecutive in the
order ``(j, i, sign)``): they start together and stop together. With a state sink, tasks and
chunks are cut on j-blocks, so every call of the sink holds whole j-blocks, and each block's
deviations at output time ``k`` are the same ``(n_u n_signs, n_x)`` matrix whatever the split
(the model's rows are independent). A *distributable* sink (:class:`StateProjection`,
:class:`~.pod.RangeSketch`) also runs on an executor's workers::

    parts = sink.parts()              # picklable, sent once with the tasks' shared plan
    part = parts(j_lo, j_hi)          # a task's empty accumulator (impulse times j_lo <= j < j_hi)
    part(k, j, i, D); part.retire(j)  # its blocks' deviations; the blocks up to j are complete
    sink.merge(part)                  # in the main process, in task order

(one task locally: the same calls), and it does its arithmetic per j-block, so its bits do not
depend on the split either.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from .. import buffers, jit
from .pod import OVERSAMPLE, SKETCH_KEY, PODBasis, RangeSketch, ritz_pod

__all__ = ["MarkovExperiments", "PerformanceExperiments", "ProjectionPart", "ProjectionParts", "StateProjection",
           "WithPerformance", "impulse_experiments", "initial_experiments", "performance_experiments",
           "direct_term"]


@dataclass(frozen=True)
class WithPerformance:
    """A model seen with its performance outputs as extra outputs: :func:`impulse_experiments`
    of ``WithPerformance(model)`` measure ``[y_k; z_k]``, ``z_k = model.performance(x_k, u_k)``
    with the nominal control at ``k`` (held at ``u[N-1]`` for ``k >= N``), so ``markov[k, j]``'s
    last ``n_z`` rows are ``dz_k / du_j`` (``j < k``). The direct term ``dz_j / du_j`` is
    :func:`direct_term`'s."""

    model: Any

# on_states(k, j, i, D): at output time k, the experiments with impulses at times j (b,) on
# channels i (b,) report D (b, n_x) = sign (x_k - xbar_k) / eps, their one-sided estimates of
# dx_k / du_j[:, i] (xbar: the nominal of their chunk, as for the outputs); whole j-blocks.
StateSink = Callable[[int, np.ndarray, np.ndarray, np.ndarray], None]


def _distributable(sink) -> bool:
    """Whether a state sink offers ``parts()`` and ``merge(part)`` (else: one local task)."""
    return callable(getattr(sink, "parts", None)) and callable(getattr(sink, "merge", None))


@dataclass
class MarkovExperiments:
    """Result of :func:`impulse_experiments`.

    Attributes
    ----------
    markov : (K+1, N, n_y, n_u) array, or (K+1, N, n_y, n_u + n_w) with disturbance channels
        ``markov[k, j] = h_{k,j}`` for ``j < k``; zero for ``j >= k``. Columns ``n_u ..`` are
        the disturbance's, ``dy_k / dw_j``.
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

    For a model with ``n_w`` disturbance channels (its attribute ``n_w``; ``step(x, u, k, w)``),
    every impulse time also has ``n_w`` experiments with the impulse in ``w`` instead of ``u``, in the same j-blocks
    (channels ``n_u .. n_u + n_w - 1``, after the inputs): their responses are the
    disturbance's Markov parameters, ``markov[..., n_u:]``. ``n_w = 0``: the inputs only, and
    every ``step`` call is ``step(x, u, k)`` as without.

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
        from the nominal's own state there, so results do not depend on the chunking). With
        ``on_states``, chunks of whole j-blocks: ``max_rollouts - 1`` state-sized vectors per
        chunk, its experiments' plus the sink's per open block (``parts().block_states``),
        rounded down to whole blocks; at least one block, which may then exceed ``max_rollouts``.
    max_lag : int or None
        Measure lags ``k - j - 1 <= max_lag`` only: each experiment runs ``max_lag + 1``
        steps past its impulse (``markov[k, j]`` stays zero beyond). None: every lag up to K.
    on_states : callable or None
        ``on_states(k, j, i, D)`` after every step, for the experiments measured at output
        time ``k``: impulse times ``j`` (b,), channels ``i`` (b,) and their state deviations
        ``D = sign (x_k - xbar_k) / eps`` (b, n_x) (central: each sign reports its own; their
        mean is the central estimate), whole j-blocks by increasing ``j``. A distributable sink
        (module docstring) runs on the executor, in tasks of its own parts; any other callable
        in this process, as one task. None (default): states are not reported.
    executor : Executor or None
        Where the experiments run (:mod:`soc_cli.executors`): tasks of whole chunks, their
        results added here in task order. None: here, one task.
    """
    N, n_u = u.shape
    if K < N:
        raise ValueError(f"impulse_experiments: K = {K} must be >= N = {N}")
    z_controls = None
    if isinstance(model, WithPerformance):   # [y; z]: z at time k with the control applied at k
        model = model.model
        z_controls = np.concatenate([u, np.repeat(u[-1:], K + 1 - N, axis=0)])
    n_w = int(getattr(model, "n_w", None) or 0)
    n_c = n_u + n_w           # the channels of the experiments: the inputs, then the disturbance's
    if max_lag is not None and max_lag < 0:
        raise ValueError(f"impulse_experiments: max_lag must be >= 0, found {max_lag}")
    u_ext = np.concatenate([u, np.repeat(u[-1:], K - N, axis=0)])
    signs = (1.0, -1.0) if central else (1.0,)
    # Experiments ordered by impulse time: (j, i, sign).
    jj, ii, ss = (a.ravel() for a in np.meshgrid(np.arange(N), np.arange(n_c), np.arange(len(signs)), indexing="ij"))
    sign = np.asarray(signs)[ss]
    E = jj.size
    n_y = model.n_y + (0 if z_controls is None else model.n_z)
    last = np.minimum(jj + 1 + (K if max_lag is None else max_lag), K)   # last output time of each
    steps_each = max(1, int(np.mean(last - jj)))
    # Tasks of experiments (one in-process, or as the executor cuts them), each run in chunks of
    # at most max_rollouts - 1 (the bits do not depend on the cut: every experiment has its own
    # columns of markov). With a state sink, tasks and chunks of whole j-blocks, and one local
    # task unless the sink is distributable.
    parts = on_states.parts() if _distributable(on_states) else None
    if on_states is None:
        chunk = max(1, max_rollouts - 1)
        tasks = [(0, E)] if executor is None else executor.split(E, steps=steps_each, multiple=1)
    else:
        block = n_c * len(signs)
        per_block = block + int(getattr(parts, "block_states", 0))
        chunk = block * max(1, (max_rollouts - 1) // per_block)
        tasks = [(0, E)] if executor is None or parts is None else executor.split(
            E, steps=steps_each, multiple=block)
    chunks = [[np.arange(c, min(hi, c + chunk)) for c in range(lo, hi, chunk)] for lo, hi in tasks]

    # The nominal alone, once: its outputs, and its state where each chunk starts.
    starts = {int(jj[sel[0]]) for task in chunks for sel in task}
    x_at: dict[int, np.ndarray] = {}
    y_nom = np.empty((K + 1, n_y))
    x = x0[None].copy()
    y_nom[0] = _outputs(model, x, z_controls, 0)[0]
    steps = 0
    for k in range(K):
        if k in starts:
            x_at[k] = x[0].copy()
        x = model.step(x, u_ext[k][None], k)
        steps += 1
        y_nom[k + 1] = _outputs(model, x, z_controls, k + 1)[0]

    plan = _Plan(u_ext, jj, ii, ss, sign, last, len(signs), eps, K, n_y, x_at, parts, int(n_w), z_controls)
    # a task: its chunks and its impulse times [j_lo, j_hi)
    work = [(task, int(jj[task[0][0]]), int(jj[task[-1][-1]]) + 1) for task in chunks if task]
    markov = np.zeros((K + 1, N, n_y, n_c))
    if on_states is not None and parts is None:
        results = [(_run_chunks(model, plan, chunks[0], on_states), None)]
    elif len(work) == 1:
        results = [_experiment_task(model, plan, work[0])]     # the workers' path, here
    else:
        results = executor.map(_experiment_task, work, shared=plan)
    for out, part in results:               # in task order: the additions of one process
        for sel, contributions, s_steps in out:
            steps += s_steps
            start = jj[sel]
            for cols, d, s in contributions:
                markov[:, start[cols], :, ii[sel[cols]]] += np.moveaxis(d, 1, 0) * (s / (eps * len(signs)))
        if part is not None:
            on_states.merge(part)
    return MarkovExperiments(markov, y_nom, steps)


def initial_experiments(model, x0: np.ndarray, u: np.ndarray, F: np.ndarray, eps: float,
                        K: int, basis: np.ndarray | None = None,
                        performance: bool = False) -> tuple[np.ndarray, np.ndarray | None, int]:
    """The outputs' response to the directions of an initial spread ``Sigma_0 = F F'``.

    ``r_0`` experiments from ``x0 + eps F[:, i]`` under the nominal control (held at
    ``u[N-1]`` for ``k >= N``, as :func:`impulse_experiments`), in one batch with the nominal
    (the model's own noise-free ``step``; ``w`` None for a model with disturbance channels).

    Parameters
    ----------
    model : black box with ``step`` and ``observe``
    x0 : (n_x,) array
    u : (N, n_u) array
    F : (n_x, r_0) array
        The initial spread's factor (the model's ``initial_spread()``).
    eps : float
        Size of the initial kick, in units of ``xi`` (``dx_0 = F xi``).
    K : int
        Last output time.
    basis : (n_x, n_z) array or None
        Performance outputs ``z = basis' dx`` (the POD basis): their response too.
    performance : bool
        The model's own performance outputs ``z_k = performance(x_k, u_k)`` (the nominal control
        at ``k``, as :class:`WithPerformance`): their response as ``g_z`` (no ``basis`` then).

    Returns
    -------
    g : (K+1, n_y, r_0) array
        ``g[k, :, i] = (y_k(x0 + eps F_i) - y_k(x0)) / eps``, ``k = 0 .. K`` (``g[0] = C F``
        to rounding for a linear observation).
    g_z : (K+1, n_z, r_0) array or None
        ``basis' (x_k(x0 + eps F_i) - x_k(x0)) / eps``, or with ``performance`` the differences of
        ``z_k`` over ``eps`` (None without either).
    model_steps : int
    """
    N, n_u = u.shape
    r_0 = F.shape[1]
    u_ext = np.concatenate([u, np.repeat(u[-1:], max(K - N, 0), axis=0)])
    X = np.concatenate([x0[None], x0[None] + eps * F.T])
    g = np.empty((K + 1, model.n_y, r_0))
    g_z = None if basis is None else np.empty((K + 1, basis.shape[1], r_0))
    if performance:
        g_z = np.empty((K + 1, model.n_z, r_0))
        u_z = np.concatenate([u, np.repeat(u[-1:], K + 1 - N, axis=0)])
    for k in range(K + 1):
        if k:
            X = model.step(X, np.repeat(u_ext[k - 1][None], r_0 + 1, axis=0), k - 1)
        Y = model.observe(X)
        g[k] = ((Y[1:] - Y[0]) / eps).T
        if performance:
            Z = model.performance(X, np.repeat(u_z[k][None], r_0 + 1, axis=0))
            g_z[k] = ((Z[1:] - Z[0]) / eps).T
        elif g_z is not None:
            g_z[k] = basis.T @ ((X[1:] - X[0]) / eps).T
    return g, g_z, K * (r_0 + 1)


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
    parts: Any = None      # a distributable sink's factory of parts, or None
    n_w: int = 0           # disturbance channels: experiments ii >= n_u kick w[ii - n_u]
    z_controls: Any = None  # (K+1, n_u): the controls of the performance outputs z_k, or None (y only)


def _outputs(model, X: np.ndarray, z_controls: np.ndarray | None, k: int) -> np.ndarray:
    """``y_k`` of the states ``X (b, n_x)`` at time ``k``, and ``z_k`` below it with performance outputs."""
    Y = model.observe(X)
    if z_controls is None:
        return Y
    return np.concatenate([Y, model.performance(X, np.repeat(z_controls[k][None], X.shape[0], axis=0))], axis=1)


def direct_term(model, x: np.ndarray, u: np.ndarray, eps: float, central: bool = False,
                max_rollouts: int = 100_000) -> np.ndarray:
    """``D_k = d performance(x_k, u_k) / d u_k`` (N, n_z, n_u) along a nominal, by differences of
    size ``eps`` (forward, or central): the performance outputs' direct term, the impulse's
    own step.

    Parameters
    ----------
    model : with ``performance(x, u) -> (B, n_z)``
    x : (N+1, n_x) or (N, n_x) nominal states; u : (N, n_u) nominal control
    """
    N, n_u = u.shape
    signs = (1.0, -1.0) if central else (1.0,)
    rows = 1 + n_u * len(signs)
    per = max(1, max_rollouts // rows)
    out = np.empty((N, model.n_z, n_u))
    kick = np.concatenate([np.zeros((1, n_u))] + [s * eps * np.eye(n_u) for s in signs])    # (rows, n_u)
    for lo in range(0, N, per):
        hi = min(N, lo + per)
        X = np.repeat(x[lo:hi], rows, axis=0)
        U = (u[lo:hi, None, :] + kick[None]).reshape(-1, n_u)
        Z = model.performance(X, U).reshape(hi - lo, rows, -1)
        if central:
            D = (Z[:, 1:1 + n_u] - Z[:, 1 + n_u:]) / (2 * eps)
        else:
            D = (Z[:, 1:] - Z[:, :1]) / eps
        out[lo:hi] = np.swapaxes(D, 1, 2)
    return out


def _experiment_task(model, plan: _Plan, task: tuple) -> tuple[list, Any]:
    """A task (on a worker, or the one task here): its chunks of experiments, and the part of
    the distributable state sink for its impulse times (None without one)."""
    chunks, j_lo, j_hi = task
    part = None if plan.parts is None else plan.parts(j_lo, j_hi)
    return _run_chunks(model, plan, chunks, part), part


def _run_chunks(model, plan: _Plan, chunks: list, on_states) -> list:
    """Each chunk ``sel`` (experiment indices, by impulse time): ``(sel, [(cols, d, sign)], steps)``
    with ``d (K+1, len(cols), n_y)`` the measured output differences of its experiments. A sink
    with ``retire`` is told when the blocks of an impulse time are done (their last output, or
    the chunk's end)."""
    jj, ii, ss, sign, last, K, eps = plan.jj, plan.ii, plan.ss, plan.sign, plan.last, plan.K, plan.eps
    retire = getattr(on_states, "retire", None)
    # a checked model's finiteness test of each step's result made by the copy into X
    later = {"finite_later": True} if callable(getattr(model, "confirm_finite", None)) else {}
    out = []
    # the chunks' states in one array, the widest chunk's (a new one per chunk is fresh pages
    # each time: at 10^6 states ~0.2 GB a chunk)
    n_x = next(iter(plan.x_at.values())).shape[0]
    room = buffers.fresh((1 + max(sel.size for sel in chunks), n_x)) if chunks else None
    for sel in chunks:
        start, stop = jj[sel], last[sel]
        k0, k1 = int(start[0]), int(stop.max())
        X = room[:1 + sel.size]
        X[0] = plan.x_at[k0]
        Y0 = np.zeros((K + 1, plan.n_y))
        resp = np.zeros((K + 1, sel.size, plan.n_y))   # y_k of each experiment (valid for j < k <= last)
        first, active = 0, 0                      # experiments first..active-1 are running
        steps = 0
        # The reference rides in row `first` (a finished experiment's row, or row 0), so the batch
        # X[first:1 + active] (reference, then the running experiments) is a slice, not a gather.
        for k in range(k0, k1):
            active = int(np.searchsorted(start, k, side="right"))
            X[1 + first:1 + active][start[first:active] == k] = X[first]
            done = first
            while first < active and stop[first] <= k:   # done: its last output was at stop <= k
                first += 1
            if first > done:
                X[first] = X[done]
            if retire is not None and first > done:
                retire(int(start[first - 1]))
            rows = slice(first, 1 + active)
            U = np.repeat(plan.u_ext[k][None], 1 + active - first, axis=0)
            kicked = first + np.flatnonzero(start[first:active] == k)
            if plan.n_w:
                n_u = U.shape[1]
                ch, at = ii[sel[kicked]], 1 + kicked - first
                Wd = np.zeros((U.shape[0], plan.n_w))
                on_u = ch < n_u
                U[at[on_u], ch[on_u]] += sign[sel[kicked]][on_u] * eps
                Wd[at[~on_u], ch[~on_u] - n_u] += sign[sel[kicked]][~on_u] * eps
                Xk = model.step(X[rows], U, k, Wd, **later)
            else:
                U[1 + kicked - first, ii[sel[kicked]]] += sign[sel[kicked]] * eps
                Xk = model.step(X[rows], U, k, **later)
            steps += Xk.shape[0]
            if later:      # the copy back tests the result's finiteness on the way (jit.copy_finite)
                model.confirm_finite(Xk, jit.copy_finite(X[rows], Xk))
            else:
                X[rows] = Xk
            Y = _outputs(model, Xk, plan.z_controls, k + 1)
            Y0[k + 1] = Y[0]
            resp[k + 1, first:active] = Y[1:]
            if on_states is not None:
                e = sel[first:active]
                on_states(k + 1, jj[e], ii[e], (Xk[1:] - Xk[0]) * (sign[e] / eps)[:, None])
        if retire is not None:
            retire(int(start[-1]))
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


class _Coordinates:
    """The projections of the impulse times ``j_lo <= j < j_hi``: what :class:`StateProjection`
    and its parts share. Coordinates ``(K+1, j_hi - j_lo, n_u, r_z)`` (made on first use; one
    snapshot's contiguous) and energies per impulse time ``(j_hi - j_lo,)``."""

    def __init__(self, U: np.ndarray, K: int, n_u: int, central: bool, j_lo: int, j_hi: int) -> None:
        self.U = U
        self.K, self.n_u, self.central = int(K), int(n_u), bool(central)
        self.j_lo, self.j_hi = int(j_lo), int(j_hi)
        self._z: np.ndarray | None = None
        self._energy = np.zeros(self.j_hi - self.j_lo)
        # the channels of a j-block's rows, (i, sign) with the sign fastest
        self._channels = np.repeat(np.arange(self.n_u), 2 if self.central else 1)

    def _coords(self) -> np.ndarray:
        if self._z is None:
            self._z = np.zeros((self.K + 1, self.j_hi - self.j_lo, self.n_u, self.U.shape[1]))
        return self._z

    def __call__(self, k: int, j: np.ndarray, i: np.ndarray, D: np.ndarray) -> None:
        """Project snapshots ``D (b, n_x)`` of whole j-blocks (``j = j0 .. j0+n-1``, each on its
        ``n_u n_signs`` rows ``(i, sign)``), one BLAS product per block."""
        D = np.asarray(D, dtype=float)
        if D.shape[0] == 0:
            return
        block = self._channels.size
        n = D.shape[0] // block
        j0 = int(j[0])
        if (D.ndim != 2 or D.shape[1] != self.U.shape[0] or n * block != D.shape[0]
                or not np.array_equal(j, np.repeat(np.arange(j0, j0 + n), block))
                or not np.array_equal(i, np.tile(self._channels, n))):
            raise ValueError(f"StateProjection: the snapshots of a call must be whole j-blocks, ({block}, "
                             f"{self.U.shape[0]}) each by channel and sign, impulse times j0, j0+1, ...")
        a = j0 - self.j_lo
        if a < 0 or a + n > self.j_hi - self.j_lo:
            raise ValueError(f"StateProjection: impulse times {j0}..{j0 + n - 1} outside [{self.j_lo}, {self.j_hi})")
        share = 0.5 if self.central else 1.0
        Z = np.matmul(D.reshape(n, block, D.shape[1]), self.U)       # (n, block, r_z): per block
        squares = np.einsum("ij,ij->i", D, D).reshape(n, block)     # per row
        energy = squares[:, 0].copy()
        for c in range(1, block):                                  # a block's rows in order
            energy += squares[:, c]
        self._energy[a:a + n] += share * energy
        z = self._coords()[k, a:a + n]
        if self.central:   # the mean of the two signs: (0 + Z+ / 2) + Z- / 2
            Z = Z.reshape(n, self.n_u, 2, -1) * share
            z += Z[:, :, 0]
            z += Z[:, :, 1]
        else:
            z += Z

    def retire(self, j: int | None = None) -> None:
        """Nothing to do: every coordinate is final as it is added."""


class StateProjection(_Coordinates):
    """Generalized Markov parameters of ``z_k = U' (x_k - xbar_k)``, as an ``on_states`` sink.

    ``markov[k, j] = U' dx_k / du_j`` (K+1, N, r_z, n_u), measured on the same entries as the
    outputs' (zero for ``j >= k`` and beyond ``max_lag``); with ``central`` the two signs'
    reports are averaged. ``energy`` is ``sum ||dx_k / du_j[:, i]||^2`` over the snapshots
    (central: the mean of the two signs' energies, an upper bound on the central estimates').

    Distributable (module docstring): a part (:class:`ProjectionPart`) holds its impulse times'
    slice of the coordinates, each j-block's ``D_j U`` its own BLAS product, and energies per
    impulse time (each summed over ``k`` in order); :meth:`merge` copies the slices in, and
    ``energy`` sums the impulse times' energies (exactly rounded). The bits do not depend on the
    split.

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
        U = np.asarray(U, dtype=float)
        if U.ndim != 2:
            raise ValueError(f"StateProjection: U must have shape (n_x, r_z), found {U.shape}")
        super().__init__(U, K, n_u, central, 0, N)

    @property
    def energy(self) -> float:
        return math.fsum(self._energy)

    @property
    def markov(self) -> np.ndarray:
        """(K+1, N, r_z, n_u) view."""
        return np.moveaxis(self._coords(), 3, 2)

    def snapshots(self) -> np.ndarray:
        """The measured snapshots' coordinates ``U' dx_k / du_j[:, i]``, ``(M, r_z)`` (zero rows,
        the unmeasured entries, left out)."""
        P = self._coords().reshape(-1, self.U.shape[1])
        return P[np.any(P != 0, axis=1)]

    def rotated(self, V: np.ndarray) -> np.ndarray:
        """The Markov parameters of ``V' z``, ``(K+1, N, V.shape[1], n_u)`` (contiguous)."""
        return np.ascontiguousarray(np.moveaxis(np.tensordot(self._coords(), V, axes=([3], [0])), 3, 2))

    def parts(self) -> "ProjectionParts":
        """A picklable factory of empty parts, one per task: ``parts(j_lo, j_hi)``."""
        return ProjectionParts(self.U, self.K, self.n_u, self.central)

    def merge(self, part: "ProjectionPart") -> None:
        """Add a part's coordinates and energies (a task's impulse times) to this projection's."""
        a, b = part.j_lo, part.j_hi
        if part._z is not None:
            if self._z is None and (a, b) == (self.j_lo, self.j_hi):
                self._z = part._z            # the one task: its array, not a copy
            else:
                self._coords()[:, a:b] += part._z
        self._energy[a:b] += part._energy


class ProjectionPart(_Coordinates):
    """A task's share of a :class:`StateProjection`: the impulse times ``j_lo <= j < j_hi``. It
    travels back without its basis (the main process has it): an unpickled part only merges."""

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["U"] = None
        return state


@dataclass(frozen=True, eq=False)
class ProjectionParts:
    """Makes a task's empty :class:`ProjectionPart` (its basis sent once, in the tasks' shared plan)."""

    U: np.ndarray
    K: int
    n_u: int
    central: bool
    block_states: int = 0        # a part holds no state-sized array per open block

    def __call__(self, j_lo: int, j_hi: int) -> ProjectionPart:
        return ProjectionPart(self.U, self.K, self.n_u, self.central, j_lo, j_hi)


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
                            central: bool = False, max_rollouts: int = 100_000, max_lag: int | None = None,
                            executor=None) -> PerformanceExperiments:
    """The impulse experiments twice: the POD of their state deviations, then its coefficients.

    Pass 1 is :func:`impulse_experiments` with a :class:`~.pod.RangeSketch` of the snapshots
    ``(x_k^{(j,i)} - xbar_k) / eps`` (every measured ``k, j, i``); pass 2 replays the same
    experiments and projects each snapshot on the sketch's basis ``Q`` (:class:`StateProjection`);
    the Rayleigh-Ritz step (:func:`~.pod.ritz_pod`) turns those coordinates into the POD modes
    ``U = Q V`` and the generalized Markov parameters of ``z = U' dx``, ``V' Q' dx / eps``: exact
    projections, so ``markov_z`` carries only the experiments' own round-off. Costs twice the
    experiments' model steps. Parameters as :func:`impulse_experiments`, plus ``modes`` (r_z); the
    sketch has :data:`~.pod.OVERSAMPLE` columns more and the key :data:`~.pod.SKETCH_KEY` (rom.h5
    records it).

    Both passes run on ``executor`` in tasks of whole j-blocks (each task's part of the sketch
    and of the projections merged here in task order), and every result is bit-identical
    whatever the executor, its tasks and ``max_rollouts``: each j-block's deviations are the same
    matrices whatever the split, each sink's products are per j-block, the sketch is summed over
    a fixed binary tree of the impulse times (:class:`~.pod.RangeSketch`), the projections are
    per entry and their energies per impulse time. Pass 1's chunks are smaller (each open j-block
    holds a partial sketch of ``modes + oversample`` state-sized columns, out of the same
    ``max_rollouts``), so ``model_steps`` counts each chunk's own nominal.
    """
    N, n_u = u.shape
    n_w = int(getattr(model, "n_w", None) or 0)      # the disturbance's channels, after the inputs
    sketch = RangeSketch(model.n_x, modes + OVERSAMPLE, SKETCH_KEY)
    first = impulse_experiments(model, x0, u, eps, K, central=central, max_rollouts=max_rollouts,
                                max_lag=max_lag, on_states=sketch, executor=executor)
    Q = sketch.basis()
    del sketch   # its n_x x l sketch: Q alone is kept through pass 2
    proj = StateProjection(Q, K, N, n_u + n_w, central)   # the disturbance's channels after the inputs
    second = impulse_experiments(model, x0, u, eps, K, central=central, max_rollouts=max_rollouts,
                                 max_lag=max_lag, on_states=proj, executor=executor)
    pod = ritz_pod(Q, proj.snapshots(), modes, proj.energy)
    markov_z = proj.rotated(pod.V)
    outputs = MarkovExperiments(first.markov, first.y_nominal, first.model_steps + second.model_steps)
    return PerformanceExperiments(outputs, markov_z, pod)
