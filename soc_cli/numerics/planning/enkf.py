"""Ensemble Kalman filter belief propagation over a black box (paper Appendix A, Sec. III.B).

The belief is carried by ``m`` ensemble members (anomalies only: no ``n_x x n_x`` matrix is
ever formed). The measurement update uses the noise-free nominal observations
``ybar_{k+1} = h(f(x_k, u_k, 0))`` (paper eq. for the nominal observations), so that, with the
ensemble's noise drawn once (common random numbers), the belief trajectory — and the cost — is a
smooth deterministic function of the controls, and finite differences of it make sense.

Many candidate control sequences are propagated in one batch. Candidates that share a prefix
with the first one (a perturbation at time ``s`` leaves ``u_0..u_{s-1}`` unchanged) join the
batch only at their start time ``s``, copying the first candidate's state there: a forward
difference costs ``N - s`` steps instead of ``N``.

Details that matter (the paper leaves them implicit): sample covariances with ``1/(m-1)``;
each draw of initial, process and measurement noise is centred across the members, or the belief
mean is biased by the sampling error (about 1 F at m = 16 for heat1d). The innovation
covariance is ``P^y = cov(h(x)) + V`` with the exact ``V`` (the members are still perturbed by
their own ``v``): a sampled ``V`` has rank ``m - 1``, singular whenever the ensemble is not
larger than the number of sensors.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from .. import buffers, jit, threads
from ...errors import NumericalError

__all__ = ["EnsembleNoise", "draw_noise", "BeliefRollout", "propagate", "enkf_analysis", "member_update",
           "member_anomalies", "anomalies_update"]


@dataclass(frozen=True)
class EnsembleNoise:
    """Common random numbers of one EnKF: drawn once, reused for every candidate control.

    Attributes
    ----------
    x0 : (m, n_x) array
        Initial anomalies, centred (``Sigma_0^{1/2} z``, or ``F xi`` for a factor ``F``).
    w : (N, m, n_u) array
        Process noise on the controls, centred across members at each k; ``(N, m, n_w)`` with
        ``disturbance``.
    v : (N+1, m, n_y) array
        Measurement noise, centred across members at each k (row 0 unused).
    V : (n_y, n_y) array
        The measurement noise covariance itself (the innovation covariance uses it exactly).
    disturbance : bool
        ``w`` is the model's disturbance, given to ``step(x, u, k, w)`` (the nominal row gets
        ``w = 0``), not added to the control.
    """

    x0: np.ndarray
    w: np.ndarray
    v: np.ndarray
    V: np.ndarray
    disturbance: bool = False

    @property
    def m(self) -> int:
        return self.x0.shape[0]


def _centred(z: np.ndarray) -> np.ndarray:
    return z - z.mean(axis=-2, keepdims=True)


def draw_noise(rng: np.random.Generator, m: int, N: int, initial_std: np.ndarray,
               W_sqrt: np.ndarray, V_sqrt: np.ndarray, initial_factor: np.ndarray | None = None,
               disturbance: bool = False) -> EnsembleNoise:
    """Draw the ensemble's noise.

    Parameters
    ----------
    rng : np.random.Generator
    m, N : int
        Ensemble size and horizon.
    initial_std : (n_x,) array
        Square roots of the diagonal of ``Sigma_0`` (used when ``initial_factor`` is None).
    W_sqrt : (n_u, n_u) array
        A square root of ``W`` (``W = W_sqrt W_sqrt'``); likewise ``V_sqrt (n_y, n_y)``.
        ``(n_w, n_w)`` with ``disturbance``.
    initial_factor : (n_x, r) array or None
        A factor ``F`` of ``Sigma_0 = F F'``: the initial anomalies are ``F xi_j``, ``xi_j ~
        N(0, I_r)`` (never an ``n_x x n_x`` matrix).
    disturbance : bool
        ``W`` is the covariance of the model's disturbance ``w`` (:class:`EnsembleNoise`).
    """
    n_x, n_u, n_y = initial_std.shape[0], W_sqrt.shape[0], V_sqrt.shape[0]
    if initial_factor is None:
        x0 = _centred(rng.standard_normal((m, n_x))) * initial_std
    else:
        x0 = _centred(rng.standard_normal((m, initial_factor.shape[1]))) @ initial_factor.T
    w = _centred(rng.standard_normal((N, m, n_u))) @ W_sqrt.T
    v = _centred(rng.standard_normal((N + 1, m, n_y))) @ V_sqrt.T
    return EnsembleNoise(x0, w, v, V_sqrt @ V_sqrt.T, disturbance)


@dataclass
class BeliefRollout:
    """What :func:`propagate` returns.

    Attributes
    ----------
    cost : (C,) array
        Belief-space cost of each candidate.
    model_steps : int
        Black-box state-steps used (sum of the batch sizes of all ``step`` calls).
    mean, std, x : (N+1, n_x) arrays or None
        Belief mean, belief standard deviation per state and the noise-free state of the first
        candidate (only with ``keep_first=True``).
    means, traces : (C, N, n_x) and (C, N) arrays or None
        Belief mean and ``tr(Sigma)`` at ``k = 1..N`` of every candidate (only with
        ``keep_all=True``; for least-squares methods).
    """

    cost: np.ndarray
    model_steps: int
    mean: np.ndarray | None = None
    std: np.ndarray | None = None
    x: np.ndarray | None = None
    means: np.ndarray | None = None
    traces: np.ndarray | None = None


def member_update(Ax: np.ndarray, Ay: np.ndarray, gain_in: np.ndarray, via: str | None = None,
                  out: np.ndarray | None = None) -> np.ndarray:
    """``P^xy (P^y)^{-1} innov_j`` for every member, ``(a, m, n_x)``, with ``P^xy = Ax' Ay / (m-1)``.

    Parameters
    ----------
    Ax : (a, m, n_x) state anomalies; Ay : (a, m, n_y) output anomalies
    gain_in : (a, n_y, m) ``(P^y)^{-1} innov'``
    via : "outputs" (``2 m n_y n_x`` flops through ``Ay' Ax``), "members" (``m^2 n_x`` through
        m x m weights) or None for the cheaper. Both keep the state axis contiguous and never
        form the ``n_x x n_y`` gain by a transposed product.
    out : (a, m, n_x) array to write the result into (the same bits as without), or None
    """
    a, m, n_x = Ax.shape
    if out is None:
        out = np.empty((a, m, n_x))
    product, work = _update_product(Ay, gain_in, via)

    def states(lo: int, hi: int) -> None:
        product(Ax[:, :, lo:hi], out[:, :, lo:hi])

    # On threads by states (threads.py; BLAS itself stays on one thread, stages/common.py): every
    # state's column is its own dot products, and the inner bounds fall on multiples of 64 states,
    # so each thread's part of the product is cut into BLAS's register tiles exactly as the whole
    # is (tested bitwise against one product).
    threads.over_ranges(states, n_x, a * m * work, align=_TILE_ALIGN, minimum=threads.PRODUCT_UPDATES)
    return out


def _update_product(Ay: np.ndarray, gain_in: np.ndarray, via: str | None):
    """The member update's products on a range of states, ``product(Ax_part, out_part)``
    (:func:`member_update`'s formula, ``via`` chosen there), and the multiply-adds per state
    and member of the second product (the threads' measure)."""
    m, n_y = Ay.shape[1], Ay.shape[2]
    if via is None:
        via = "outputs" if 2 * n_y < m else "members"
    if via == "outputs":
        left = np.swapaxes(Ay, 1, 2)                           # (a, n_y, m)
        right = np.swapaxes(gain_in, 1, 2)                     # (a, m, n_y)

        def product(Ax: np.ndarray, out: np.ndarray) -> None:
            S = np.matmul(left, Ax)                            # (a, n_y, states)
            np.divide(S, m - 1, out=S)
            np.matmul(right, S, out=out)

        return product, n_y
    weights = np.swapaxes(Ay @ gain_in / (m - 1), 1, 2)        # (a, m, m)

    def product(Ax: np.ndarray, out: np.ndarray) -> None:
        np.matmul(weights, Ax, out=out)

    return product, m


_TILE_ALIGN = 64      # states; a multiple of every OpenBLAS dgemm kernel's unroll along them

# The forecast's anomalies of one tile of states, all members and candidates (bytes): they stay
# in the core's cache (1 MB of L2 on the benches' VM) from the pass that makes them to the
# products that read them
_FUSE_BYTES = 512 * 2**10


def anomalies_update(E: np.ndarray, Ay: np.ndarray, gain_in: np.ndarray, via: str | None = None,
                     out: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``mean, Ax = member_anomalies(E)``, then ``member_update(Ax, Ay, gain_in, via, out)``: the
    forecast's member means ``(a, n_x)`` and the update ``(a, m, n_x)``, the same bits.

    Where numba runs, tile by tile of states (:data:`_FUSE_BYTES` of anomalies, its bounds on
    multiples of :data:`_TILE_ALIGN`, the tiles shared out over the threads): each tile's
    anomalies are made into a scratch that stays in cache and the products read them there, so
    the ``(a, m, n_x)`` anomalies are never written out and read back (at 10^6 states and 10
    members, 80 MB each way a step, the step's passes being bound by memory). The products of a
    tile are BLAS's on its columns, as those of a thread's range are (:func:`member_update`).
    """
    a, m, n_x = E.shape
    if not (jit.enabled() and E.strides[2] == E.itemsize) or n_x == 0:
        mean, Ax = member_anomalies(E)
        return mean, member_update(Ax, Ay, gain_in, via, out)
    if out is None:
        out = np.empty((a, m, n_x))
    product, work = _update_product(Ay, gain_in, via)
    width = max(_TILE_ALIGN, _FUSE_BYTES // (8 * a * m) // _TILE_ALIGN * _TILE_ALIGN)
    # the last tile takes the rest (up to 2 widths): never a sliver of a few states, which numpy
    # would hand to another BLAS routine than the product's (a single column: gemv, not gemm)
    tiles = max(1, n_x // width)
    mean = np.empty((a, n_x))
    kernel = jit.compiled(_anomalies_kernel)

    def some_tiles(t_lo: int, t_hi: int) -> None:
        scratch = np.empty(a * m * min(n_x, 2 * width))
        for t in range(t_lo, t_hi):
            lo, hi = t * width, (n_x if t == tiles - 1 else (t + 1) * width)
            Ax = scratch[:a * m * (hi - lo)].reshape(a, m, hi - lo)
            kernel(E, mean, Ax, lo, hi, 0)              # the anomalies into the tile's scratch
            product(Ax, out[:, :, lo:hi])

    # on threads by whole tiles: a tile's bounds do not depend on the thread count
    threads.over_ranges(some_tiles, tiles, a * m * (work + 1) * width, minimum=threads.PRODUCT_UPDATES)
    return mean, out


def member_anomalies(E: np.ndarray, out: np.ndarray | None = None,
                     add: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The members' mean ``(a, n_x)`` and anomalies ``E - mean`` ``(a, m, n_x)`` of ``E (a, m, n_x)``.

    numpy's ``E.mean(axis=1)`` (the members added one after another in order, then divided by
    ``m``) and ``E - mean[:, None]``: where numba runs (:func:`soc_cli.numerics.jit.enabled`) one
    compiled sweep without temporaries and the same operations in the same order (no
    fastmath), so the same bits; ``out`` receives the anomalies (a new array when None).
    ``add (a, m, n_x)``: first ``E += add`` in place (numpy's ``np.add(E, add, out=E)``), in the
    same sweep as the mean (the analysis' update and the posterior's statistics in one pass).
    """
    a, m, n_x = E.shape
    if out is None:
        out = np.empty((a, m, n_x))
    if (jit.enabled() and E.strides[2] == E.itemsize and out.flags.c_contiguous
            and (add is None or add.strides[2] == add.itemsize)):
        mean = np.empty((a, n_x))
        # on threads (threads.py), each its own states: every state's operations as in one sweep
        if add is None:
            kernel = jit.compiled(_anomalies_kernel)
            threads.over_ranges(lambda lo, hi: kernel(E, mean, out, lo, hi, lo), n_x, a * m)
        else:
            kernel = jit.compiled(_added_anomalies_kernel)
            threads.over_ranges(lambda lo, hi: kernel(E, add, mean, out, lo, hi), n_x, a * m)
        return mean, out
    if add is not None:
        np.add(E, add, out=E)
    mean = E.mean(axis=1)
    np.subtract(E, mean[:, None, :], out=out)
    return mean, out


# The kernels loop over 1-D views with one index from 0 (a row's states): LLVM vectorizes those
# loops, not the same loops written with 3-D indices (3-4x slower here).
def _anomalies_kernel(E, mean, out, i0, i1, o0):  # pragma: no cover - compiled by numba
    """:func:`member_anomalies` on the states ``i0..i1-1``, their anomalies into ``out[:, :, o0:o0 +
    i1 - i0]`` (``o0 = i0``: the whole array's; 0: a tile's scratch, :func:`anomalies_update`)."""
    a, m, n = E.shape
    w = i1 - i0
    for c in range(a):
        mc = mean[c, i0:i1]
        e = E[c, 0, i0:i1]
        for i in range(w):
            mc[i] = e[i]
        for j in range(1, m):
            e = E[c, j, i0:i1]
            for i in range(w):
                mc[i] += e[i]
        for i in range(w):
            mc[i] /= m
        for j in range(m):
            e = E[c, j, i0:i1]
            o = out[c, j, o0:o0 + w]
            for i in range(w):
                o[i] = e[i] - mc[i]


def _added_anomalies_kernel(E, add, mean, out, i0, i1):  # pragma: no cover - compiled by numba
    """:func:`member_anomalies` with ``add`` on the states ``i0..i1-1``."""
    a, m, n = E.shape
    w = i1 - i0
    for c in range(a):
        mc = mean[c, i0:i1]
        for j in range(m):
            e = E[c, j, i0:i1]
            d = add[c, j, i0:i1]
            if j == 0:
                for i in range(w):
                    v = e[i] + d[i]
                    e[i] = v
                    mc[i] = v
            else:
                for i in range(w):
                    v = e[i] + d[i]
                    e[i] = v
                    mc[i] += v
        for i in range(w):
            mc[i] /= m
        for j in range(m):
            e = E[c, j, i0:i1]
            o = out[c, j, i0:i1]
            for i in range(w):
                o[i] = e[i] - mc[i]


def enkf_analysis(E: np.ndarray, Eo: np.ndarray, y: np.ndarray, v: np.ndarray, V: np.ndarray,
                  k: int | None = None) -> np.ndarray:
    """The stochastic EnKF's analysis step (perturbed observations), for ``a`` ensembles at once.

    With anomalies ``A = E - mean(E)``, ``A_o = Eo - mean(Eo)`` over the members::

        P^y   = A_o' A_o / (m - 1) + V
        E_a,j = E_j + P^xy (P^y)^{-1} (y - (Eo_j + v_j)),     P^xy = A' A_o / (m - 1)

    (DAPPER's ``EnKF_analysis`` with ``upd_a="PertObs"``; Burgers, van Leeuwen & Evensen, Mon.
    Wea. Rev. 126 (1998)). The innovation covariance
    takes the exact ``V``, not the sampled one, and ``P^xy`` is never formed as an
    ``n_x x n_y`` matrix (:func:`member_update`).

    Parameters
    ----------
    E : ndarray, shape (a, m, n_x)
        The forecast members of each ensemble.
    Eo : ndarray, shape (a, m, n_y)
        Their observations ``h(E_j)`` (noise-free).
    y : ndarray, shape (a, n_y)
        The observation each ensemble is updated with.
    v : ndarray, shape (m, n_y)
        The members' observation perturbations (``N(0, V)`` draws; shared by the ensembles).
    V : ndarray, shape (n_y, n_y)
        Observation noise covariance, positive definite.
    k : int, optional
        The time step, named in the error.

    Returns
    -------
    ndarray, shape (a, m, n_x)
        The analysis members.

    Raises
    ------
    NumericalError
        ``P^y`` is singular.
    """
    return _analysis(E, Eo, y, v, V, k, E.copy())[0]


def _analysis(E, Eo, y, v, V, k, out, scratch=None):
    """:func:`enkf_analysis` written into ``out`` (``out`` may be ``E`` itself: in place; None:
    the update ``E_a - E`` is returned, not added), and the forecast's member means ``(a, n_x)``;
    ``scratch``: an ``(a, m, n_x)`` array the update is made in (or None). The same bits either way."""
    m = E.shape[1]
    Ay = Eo - Eo.mean(axis=1, keepdims=True)              # (a, m, n_y)
    Py = np.swapaxes(Ay, 1, 2) @ Ay / (m - 1) + V         # (a, n_y, n_y)
    innov = y[:, None, :] - (Eo + v)                      # (a, m, n_y), perturbed observations
    try:
        gain_in = np.linalg.solve(Py, np.swapaxes(innov, 1, 2))  # (a, n_y, m)
    except np.linalg.LinAlgError:
        at = "" if k is None else f" at k={k}"
        raise NumericalError(
            f"EnKF: the innovation covariance cov(h(x)) + V is singular{at} (V must be positive definite)"
        ) from None
    # the forecast's anomalies and the update in one pass over the states (anomalies_update)
    mean, update = anomalies_update(E, Ay, gain_in, out=scratch)
    return (update if out is None else np.add(E, update, out=out)), mean


# The belief means of a least-squares residual (C N n_x: ~1 GB per candidate at 10^6 states),
# handed to the next residual of the stage once the last one is dropped (buffers.py: lasting)
_MEANS = buffers.Recycler(keep=1, lasting=True)


def release_means() -> None:
    """Let go of the free belief means kept for the next residual (belief.release_residuals)."""
    _MEANS.release()


# The analysis' two scratch arrays (a, m, n_x), the same shapes in every propagation of a stage
# (at 10^6 states 0.3 GB each for two candidates of 20 members)
_WORK = buffers.Recycler(keep=2, lasting=True)


StageCost = Callable[[int, np.ndarray, np.ndarray], np.ndarray]


def propagate(model, U: np.ndarray, x0: np.ndarray, noise: EnsembleNoise, state_cost: StageCost,
              control_cost: Callable[[np.ndarray], np.ndarray], start: np.ndarray | None = None,
              keep_first: bool = False, keep_all: bool = False,
              input_cost: StageCost | None = None) -> BeliefRollout:
    """Propagate the EnKF belief along each candidate control sequence (paper Algorithm 2).

    Parameters
    ----------
    model : object with ``step`` and ``observe`` (the black box)
    U : (C, N, n_u) array
        Candidate control sequences. Candidate 0 is the reference.
    x0 : (n_x,) array
        Initial belief mean ``mu_0``.
    noise : EnsembleNoise
    state_cost : callable ``(k, mu (C, n_x), trace (C,)) -> (C,)``
        Cost of the belief at time ``k`` (k = 1..N).
    control_cost : callable ``(u (C, n_u)) -> (C,)``
    start : (C,) int array, optional
        ``start[c]``: candidate ``c`` equals candidate 0 before this time (``U[c, :start[c]] ==
        U[0, :start[c]]``, the caller's promise), so it joins the batch at ``start[c]``.
        Must be non-decreasing with ``start[0] == 0``. Default: all zero.
    keep_first : bool
        Also return the belief and noise-free trajectory of candidate 0.
    keep_all : bool
        Also return the belief mean and trace of every candidate at every time (memory
        ``C N n_x``).
    input_cost : callable ``(k, mu_k (a, n_x), u_k (a, n_u)) -> (a,)``, optional
        Cost of the pair ``(mu_k, u_k)`` at ``k = 0..N-1`` (the task's performance outputs and
        rate weight), for the first ``a`` candidates, before the step; None: none.
    """
    C, N, n_u = U.shape
    n_x = x0.shape[0]
    m = noise.m
    # a checked model leaves each step's finiteness test to the analysis' pass (below)
    later = {"finite_later": True} if callable(getattr(model, "confirm_finite", None)) else {}
    start = np.zeros(C, dtype=int) if start is None else np.asarray(start, dtype=int)
    if start.shape != (C,) or start[0] != 0 or np.any(np.diff(start) < 0) or start[-1] > N:
        raise ValueError("propagate: start must be non-decreasing, start[0] = 0 and start <= N")

    # Members and the noise-free nominal of each active candidate ride in one batch:
    # (active, m + 1, n_x), row m is the nominal. The model's result becomes the next batch
    # (no copy); a joining candidate copies candidate 0's state.
    X = buffers.fresh((1, m + 1, n_x))
    np.add(x0, noise.x0, out=X[0, :m])
    X[0, m] = x0
    cost = np.zeros(C)
    cost_prefix = np.zeros(N + 1)  # cost of candidate 0 accumulated up to each k
    steps = 0
    mean = buffers.fresh((N + 1, n_x)) if keep_first else None      # (fresh: buffers.py)
    std = buffers.fresh((N + 1, n_x)) if keep_first else None
    xs = buffers.fresh((N + 1, n_x)) if keep_first else None
    means = _MEANS.empty((C, N, n_x)) if keep_all else None     # every entry written below
    traces = np.empty((C, N)) if keep_all else None
    if keep_first:
        mean[0] = X[0, :m].mean(axis=0)
        std[0] = X[0, :m].std(axis=0, ddof=1)
        xs[0] = x0
    active = 1
    work = None
    for k in range(N):
        joining = int(np.searchsorted(start, k, side="right"))
        if joining > active:
            grown = buffers.fresh((joining, m + 1, n_x))      # (faulted on the threads: buffers.py)
            grown[:active] = X
            grown[active:] = X[0]
            X = grown
            cost[active:joining] = cost_prefix[k]
            if keep_all:  # the shared prefix
                means[active:joining, :k] = means[0, :k]
                traces[active:joining, :k] = traces[0, :k]
            active = joining
        Xa = X
        u = U[:active, k]                                     # (a, n_u)
        if input_cost is not None:
            cost[:active] += input_cost(k, Xa[:, :m].mean(axis=1), u)
        inputs = np.empty((active, m + 1, n_u))
        if noise.disturbance:    # the members' w, the nominal's none (0), through step's w
            inputs[:] = u[:, None, :]
            w = np.zeros((active, m + 1, noise.w.shape[2]))
            w[:, :m] = noise.w[k]
            flat = model.step(Xa.reshape(-1, n_x), inputs.reshape(-1, n_u), k, w.reshape(-1, w.shape[2]), **later)
        else:
            inputs[:, :m] = u[:, None, :] + noise.w[k]
            inputs[:, m] = u
            flat = model.step(Xa.reshape(-1, n_x), inputs.reshape(-1, n_u), k, **later)
        steps += flat.shape[0]
        Xf = flat.reshape(active, m + 1, n_x)
        Y = model.observe(flat).reshape(active, m + 1, -1)
        if work is None or work[0].shape[0] != active:     # scratch for the analysis, per batch size
            work = (_WORK.empty((active, m, n_x)), _WORK.empty((active, m, n_x)))   # written whole
        # the members' analysis against the noise-free nominal observation (row m), in place
        post = Xf[:, :m]
        update, forecast = _analysis(post, Y[:, :m], Y[:, m], noise.v[k + 1], noise.V, k + 1, None, work[1])
        if later:
            # the step's result is finite if the forecast members' means are (a non-finite member
            # shows in its state's mean) and the nominal rows are: the model's test, made by
            # the analysis' own pass (CheckedModel.confirm_finite); observe saw the result first
            nominal = all(jit.all_finite(Xf[c, m]) for c in range(active))
            model.confirm_finite(flat, forecast if nominal else False)
        X = Xf
        mu, dev = member_anomalies(post, work[0], add=update)     # post += update, then its statistics
        trace = np.einsum("amn,amn->a", dev, dev) / (m - 1)
        cost[:active] += control_cost(u) + state_cost(k + 1, mu, trace)
        cost_prefix[k + 1] = cost[0]
        if keep_all:
            means[:active, k] = mu
            traces[:active, k] = trace
        if keep_first:
            mean[k + 1] = mu[0]
            std[k + 1] = np.sqrt(np.einsum("mn,mn->n", dev[0], dev[0]) / (m - 1))
            xs[k + 1] = Xf[0, m]
    if active < C:  # candidates that start at N differ from candidate 0 in nothing that was run
        cost[active:] = cost_prefix[N]
        if keep_all:
            means[active:] = means[0]
            traces[active:] = traces[0]
    X = None
    buffers.release()    # the model's last outputs, free now (buffers.py)
    return BeliefRollout(cost, steps, mean, std, xs, means, traces)
