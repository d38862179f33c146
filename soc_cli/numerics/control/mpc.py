"""Receding-horizon constrained LQ control (MPC) on the ROM, batched over Monte Carlo runs.

At step ``k`` every run solves, from its Kalman estimate ``da_hat_k`` (docs/design.md eq. (k_1)),

    min  sum_{i=k}^{k+H-1} (da_i' Q_i da_i + du_i' R_i du_i) + da_{k+H}' S_{k+H} da_{k+H}
    s.t. da_{i+1} = A_i da_i + B_i du_i,  da_k = da_hat_k,  lower_i <= du_i <= upper_i,

with ``H = min(horizon, N - k)``, and applies the first move. The terminal weight is the LQR
cost-to-go ``S`` of :func:`~soc_cli.numerics.control.lqg.lqr_gains`, so with no bound active the move
is the LQR move ``-L_k da_hat_k`` exactly (dynamic programming). Condensed in the moves
``U = (du_k, ..., du_{k+H-1})`` the problem is a box-constrained QP

    min 0.5 U' H_k U + (F_k da_hat_k)' U    s.t.  lower <= U <= upper,

whose Hessian ``H_k`` and linear map ``F_k`` depend on ``k`` only; they are formed once.

The design's whole task enters the same way: its cross term ``2 da_i' M_i du_i`` (a task on
performance outputs with a direct term, gains.h5's ``M`` and per-step ``R``) in the condensing
(:func:`condense`), and the task's rate weight ``(du_i - du_{i-1})' R_d (du_i - du_{i-1})``
through the state augmented with the move applied last (:mod:`~soc_cli.numerics.control.rate`):
the QP's state is ``[da_hat_k; du_{k-1}]`` and its terminal weight the rate design's augmented
cost-to-go, so the unconstrained move is again the design's ``-L_k da_hat_k - L_u,k du_{k-1}``.

The box QPs of all runs share ``H_k`` and are solved together by
:class:`~soc_cli.numerics.control.boxqp.BoxQP`: the
unconstrained minimizer, then a primal-dual active-set (semismooth Newton) iteration with a
primal active-set fallback. Every row-wise product goes through
:func:`~soc_cli.numerics.batching.rows_times` and every row stops on its own test, so a run's moves
are bit-identical whatever batch (of a multiple of :data:`~soc_cli.numerics.batching.TILE` runs)
it is simulated in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from soc_cli.errors import NumericalError

from .. import validation as check
from ..batching import rows_times
from ..linear import ROM, Gains
from .boxqp import BoxQP, BoxQPResult
from .lqg import InitialMeasurement, kalman_step
from .rate import augment, augmented_cost_to_go

__all__ = ["condense", "MPCController", "MPCCounters", "OutputBounds", "OutputMPC", "RateLimitMPC", "summarize"]


def condense(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, S_end: np.ndarray, M: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Condensed Hessian and linear map of a horizon's LQ cost, for a stack of horizons.

    For ``da_{s+1} = A_s da_s + B_s du_s`` (``s = 0 .. H-1``) and
    ``J = sum_{s<H} (da_s' Q_s da_s + du_s' R_s du_s + 2 da_s' M_s du_s) + da_H' S_end da_H``,
    ``J / 2 = 0.5 U' Hess U + (F da_0)' U + const`` in ``U = (du_0, ..., du_{H-1})``.
    With ``P_H = S_end``, ``P_s = Q_s + A_s' P_{s+1} A_s`` (the cost-to-go of the free
    system), ``V_j = P_{j+1} B_j``, ``Y_j = A_j' V_j + M_j`` and ``Phi(t, s) = A_{t-1} ... A_s``:

        Hess_jj = R_j + B_j' V_j,
        Hess_ij = B_i' Phi(j, i+1)' Y_j     (i < j),
        F_j     = Y_j' Phi(j, 0),

    all from one backward sweep of ``Z_j <- A_s' Z_j``: ``O(H r^3 + H^2 r^2 n_u)`` flops per
    horizon, no stacked prediction matrices. (``M = 0``: ``Phi(j, i+1)' Y_j = Phi(j+1, i+1)' V_j``.)

    Parameters
    ----------
    A : ndarray, shape (H, ..., r, r)
        The horizon's steps first; the other leading dimensions (``...``, one horizon per
        index) broadcast among all five arguments.
    B : ndarray, shape (H, ..., r, n_u)
    Q : ndarray, shape (H, ..., r, r)
        ``Q[0]`` (a constant of the problem) is not used.
    R : ndarray, shape (H, ..., n_u, n_u)
    S_end : ndarray, shape (..., r, r)
    M : ndarray, shape (H, ..., r, n_u), or None
        Cross weights (None: none).

    Returns
    -------
    Hess : ndarray, shape (..., H n_u, H n_u)
        Symmetric.
    F : ndarray, shape (..., H n_u, r)
    """
    H = len(B)
    r, n_u = B[0].shape[-2:]
    n = H * n_u
    lead = np.broadcast_shapes(A[0].shape[:-2], B[0].shape[:-2], R[0].shape[:-2], S_end.shape[:-2])
    T = np.swapaxes
    P = S_end
    V = [None] * H
    for s in range(H - 1, -1, -1):
        V[s] = P @ B[s]
        if s > 0:
            P = Q[s] + T(A[s], -1, -2) @ P @ A[s]
            P = 0.5 * (P + T(P, -1, -2))
    Hess = np.zeros(lead + (n, n))
    Z = np.zeros(lead + (r, n))     # columns of block j after step s: Phi(j, s)' Y_j, j >= s
    for s in range(H - 1, -1, -1):
        blk = slice(s * n_u, (s + 1) * n_u)
        Z[..., blk] = V[s]
        Hess[..., blk, s * n_u:] = T(B[s], -1, -2) @ Z[..., s * n_u:]
        Hess[..., blk, blk] += R[s]
        Z[..., s * n_u:] = T(A[s], -1, -2) @ Z[..., s * n_u:]
        if M is not None:
            Z[..., blk] += M[s]
    upper = np.triu(np.ones((n, n), dtype=bool))
    Hess = np.where(upper, Hess, T(Hess, -1, -2))
    return 0.5 * (Hess + T(Hess, -1, -2)), T(Z, -1, -2)


@dataclass
class MPCCounters:
    """Work and saturation of an :class:`MPCController`, summed over all its batches of runs.

    Attributes
    ----------
    solves : int
        Row-steps solved (runs x steps).
    iterations : int
        Equality-constrained solves summed over row-steps (0 for an unconstrained one).
    max_iterations : int
        The most any row-step took.
    constrained : int
        Row-steps whose unconstrained minimizer violated a bound somewhere in the horizon.
    saturated : int
        Row-steps whose first move (the applied one) has a component on a bound.
    unconverged : int
        Row-steps that stopped (on ``max_iter`` or round-off) above ``tol``.
    """

    solves: int = 0
    iterations: int = 0
    max_iterations: int = 0
    constrained: int = 0
    saturated: int = 0
    unconverged: int = 0

    def add(self, res: BoxQPResult, first_on_bound: np.ndarray) -> None:
        """Count one step's QPs; ``first_on_bound (R,)`` marks first moves on a bound."""
        self.solves += res.x.shape[0]
        self.iterations += int(res.iterations.sum())
        self.max_iterations = max(self.max_iterations, int(res.iterations.max(initial=0)))
        self.constrained += int(res.constrained.sum())
        self.saturated += int(first_on_bound.sum())
        self.unconverged += int((~res.converged).sum())


class MPCController(InitialMeasurement):
    """Receding-horizon constrained LQ control on the ROM with the Kalman filter of LQG.

    Implements the controller protocol of :mod:`soc_cli.numerics.control.controllers`: ``control(k)``
    solves every run's QP from its estimate ``da_hat_k`` and returns the first moves;
    ``update`` runs :func:`~soc_cli.numerics.control.lqg.kalman_step` with the applied deviation, as
    :class:`~soc_cli.numerics.control.controllers.LQGController` does. Every step's condensed QP
    (:func:`condense`) and solver (:class:`BoxQP`) are formed in the constructor: per step a
    Hessian and its inverse ``(H n_u, H n_u)`` and a map ``(H n_u, r)``, 14 MB at
    ``N = 250, r = 40, n_u = 5, H = 10``.

    Parameters
    ----------
    rom : ROM
        ``A (N, r, r)``, ``B (N, r, n_u)``, ``C (N+1, n_y, r)``.
    gains : Gains
        ``K (N+1, r, n_y)`` the Kalman gains (:func:`~soc_cli.numerics.control.lqg.kalman_gains`);
        ``S (N+1, r, r)`` the LQR cost-to-go (:func:`~soc_cli.numerics.control.lqg.lqr_gains`), the
        terminal weights: with no bound active the move is the LQR move ``-L_k da_hat_k``;
        ``Q (N+1, r, r)`` the LQR design's state weights, ``Q[i]``, ``k < i < k + H``, entering
        step ``k``'s problem (``Q[N]``, the terminal weight, is ``S[N]``); ``M`` (with ``R``
        per step) the design's cross term, where it has one; ``R_d`` and ``S_u`` where it was
        designed with the task's rate weight (the QP's state is then ``[da_hat_k; du_{k-1}]``).
    R : ndarray, shape (N, n_u, n_u) or (n_u, n_u)
        The LQR design's control weights, positive definite.
    bounds : (lower, upper), each ndarray of shape (N, n_u) or (n_u,)
        Bounds on the deviation ``du_k`` (the task's bounds minus the nominal control);
        ``-inf`` / ``+inf`` allowed.
    horizon : int
        Prediction horizon (shortened to ``N - k`` near the end).
    max_iter : int
        QP iterations (equality-constrained solves) per run and step at most.
    tol : float
        Relative KKT residual at which a run's QP iteration stops.
    warm_start : bool
        Start each run's QP from its previous plan shifted by one step (:meth:`BoxQP.solve`'s
        ``x0``) instead of from the bounds its unconstrained minimizer violates. Off by
        default: the shifted plan is the worse guess on noise-driven plans (equality solves
        per constrained QP, warm against cold: 3.2 against 1.8 on the paper's heat1d with
        saturation, 1.98 against 1.41 on a 1000-run loop of a random ROM of order 40).

    Attributes
    ----------
    last : BoxQPResult or None
        The QP result of the last :meth:`control` call.
    counters : MPCCounters
        Totals over every batch since construction (:meth:`report`).

    Raises
    ------
    ValueError
        Wrong shapes, gains that do not fit the ROM or lack ``S`` or ``Q``, ``lower > upper``,
        a bad ``horizon``, ``max_iter`` or ``tol``.
    NumericalError
        Non-finite model or weights, or a condensed Hessian that is not positive definite.
    """

    def __init__(
        self,
        rom: ROM,
        gains: Gains,
        R: np.ndarray,
        bounds: tuple[np.ndarray, np.ndarray],
        horizon: int,
        max_iter: int,
        tol: float,
        *,
        warm_start: bool = False,
    ) -> None:
        name = "MPCController"
        gains.check_fits(rom, name)
        rate = gains.R_d
        gains.require(name, "S", "Q", *(("S_u",) if rate is not None else ()))
        A, B, C, K, S = rom.A, rom.B, rom.C, gains.K, gains.S
        N, r, n_u = rom.N, rom.r, rom.n_u
        Q = gains.Q[:N]
        R = check.per_step(name, "R", R, N, (n_u, n_u))
        M = gains.M
        lower, upper = bounds
        lower = check.per_step(name, "lower", lower, N, (n_u,))
        upper = check.per_step(name, "upper", upper, N, (n_u,))
        if np.any(np.isnan(lower)) or np.any(np.isnan(upper)) or np.any(lower > upper):
            raise ValueError(f"{name}: the bounds must satisfy lower <= upper (no NaN)")
        for label, v in (("horizon", horizon), ("max_iter", max_iter)):
            if not (isinstance(v, (int, np.integer)) and v >= 1):
                raise ValueError(f"{name}: {label} must be an integer >= 1, found {v!r}")
        if not tol > 0:
            raise ValueError(f"{name}: tol must be > 0, found {tol!r}")
        for label, v in (("A", A), ("B", B), ("C", C), ("K", K), ("Q", Q), ("R", R), ("S", S)):
            check.finite(name, label, v, per_step=True)

        self.A, self.B, self.C, self.K = A, B, C, K
        self.n_u = n_u
        self.rate = rate is not None
        if self.rate:
            # the QP's state [da; du_{k-1}]: the ROM augmented with the move applied last (rate.py)
            A, B, Q, R, _, M = augment(A, B, Q, R, S[N], M, rate)
            S = augmented_cost_to_go(S, gains.S_u)
        self.max_iter, self.tol = int(max_iter), float(tol)
        self.warm_start = bool(warm_start)
        # The full horizons in one batched condensing, then the shrinking ones near the end.
        H = min(int(horizon), N)
        full = N - H + 1
        Hess_full, F_full = condense(*([X[s:s + full] for s in range(H)] for X in (A, B, Q, R)), S[H:],
                                     None if M is None else [M[s:s + full] for s in range(H)])
        self.qp: list[BoxQP] = []
        self.F: list[np.ndarray] = []       # (H_k n_u, r): g = F_k da_hat
        self.lower: list[np.ndarray] = []   # (H_k n_u,) the horizon's bounds, stacked
        self.upper: list[np.ndarray] = []
        for k in range(N):
            Hess, F = ((Hess_full[k], F_full[k]) if k < full else
                       condense(A[k:], B[k:], Q[k:], R[k:], S[N], None if M is None else M[k:]))
            try:
                self.qp.append(BoxQP(Hess))
            except NumericalError as err:
                raise NumericalError(
                    f"{name}: breakdown at k={k}: the condensed Hessian: {err}; R must be "
                    "positive definite and Q, S positive semi-definite"
                ) from None
            end = min(N, k + H)
            self.F.append(np.ascontiguousarray(F))
            self.lower.append(lower[k:end].ravel())
            self.upper.append(upper[k:end].ravel())
        self.da_hat = np.zeros((0, r))
        self.du_last = np.zeros((0, n_u))
        self.plan: np.ndarray | None = None
        self.last: BoxQPResult | None = None
        self.counters = MPCCounters()

    def reset(self, runs: int) -> None:
        self.da_hat = np.zeros((runs, self.A.shape[1]))
        self.du_last = np.zeros((runs, self.n_u))
        self.plan = None
        self.last = None

    def state(self) -> np.ndarray:
        """The QP's initial state, ``(R, r)`` the estimates (``(R, r + n_u)`` with the rate
        weight: the estimates and the moves applied last)."""
        return np.concatenate([self.da_hat, self.du_last], axis=1) if self.rate else self.da_hat

    def control(self, k: int) -> np.ndarray:
        """First moves ``du_k (R, n_u)`` of every run's QP, inside the bounds."""
        g = rows_times(self.state(), self.F[k])
        x0 = None
        if self.warm_start and self.plan is not None:
            # The shifted plan, its last move repeated while the horizon does not shrink.
            x0 = self.plan[:, self.n_u:]
            if x0.shape[1] < g.shape[1]:
                x0 = np.concatenate([x0, self.plan[:, -self.n_u:]], axis=1)
        res = self.qp[k].solve(g, self.lower[k], self.upper[k], x0, max_iter=self.max_iter, tol=self.tol)
        self.plan = res.x
        self.last = res
        du = res.x[:, :self.n_u].copy()
        on_bound = (du == self.lower[k][:self.n_u]) | (du == self.upper[k][:self.n_u])
        self.counters.add(res, np.any(on_bound, axis=1))
        return du

    def update(self, k: int, du: np.ndarray, dy_next: np.ndarray) -> None:
        self.da_hat = kalman_step(self.da_hat, du, dy_next, self.A[k], self.B[k], self.C[k + 1], self.K[k + 1])
        if self.rate:
            self.du_last = np.array(du, dtype=float)

    def report(self) -> dict:
        """The QPs' work and saturation, as totals over every run and step simulated (additive
        over chunks of runs, ``*_max`` by maximum); :func:`summarize` turns them into rates."""
        c = self.counters
        return {
            "qp_solves": c.solves, "qp_iterations": c.iterations, "qp_iterations_max": c.max_iterations,
            "qp_constrained": c.constrained, "qp_first_move_on_bound": c.saturated, "qp_unconverged": c.unconverged,
        }


def summarize(totals: dict, runs: int) -> dict:
    """summary.json's fields of the mpc controller from :meth:`MPCController.report`'s totals."""
    per = max(int(totals.get("qp_solves", 0)), 1)
    return {
        "qp_iterations_mean": totals.get("qp_iterations", 0) / per,
        "qp_iterations_max": int(totals.get("qp_iterations_max", 0)),
        "qp_constrained_fraction": totals.get("qp_constrained", 0) / per,
        "first_move_on_bound_fraction": totals.get("qp_first_move_on_bound", 0) / per,
        "qp_unconverged": int(totals.get("qp_unconverged", 0)),
    }


@dataclass(frozen=True)
class OutputBounds:
    """Bounds on the ROM's performance outputs for :class:`OutputMPC`, held softly.

    ``z_k = z_nominal_k + C_z,k da_k + D_z,k du_k`` must stay within ``[lower, upper]`` at the
    steps ``active[k]``; a violation costs ``penalty`` per unit (an exact L1 penalty: with
    ``penalty`` above the constraints' multipliers the bounds hold wherever they can, and the QP
    is feasible whatever the estimate).

    Attributes
    ----------
    C_z : (N+1, n_z, r); D_z : (N, n_z, n_u) or None (no direct term)
    z_nominal : (N, n_z) the outputs along the nominal
    lower, upper : (n_z,) or None (-inf / +inf allowed)
    active : (N,) bool, the steps the bounds hold at
    penalty : float, the L1 weight (in the units of the QP's objective ``J / 2``)
    margin : (N, n_z) or None, a back-off: the bounds the QP holds are tightened by it
        (``output_margin`` times :func:`prediction_std`), so the true outputs keep them with
        the filter's one-step uncertainty
    """

    C_z: np.ndarray
    D_z: np.ndarray | None
    z_nominal: np.ndarray
    lower: np.ndarray | None
    upper: np.ndarray | None
    active: np.ndarray
    penalty: float
    margin: np.ndarray | None = None


def prediction_std(rom: ROM, gains: Gains, W: np.ndarray, C_z: np.ndarray) -> np.ndarray:
    """``sigma (N, n_z)``: standard deviations of ``z_i`` predicted one step ahead by the ROM's
    Kalman filter, ``sqrt(diag(C_z,i (A P_{i-1} A' + B W B') C_z,i'))`` (``sigma_0`` from
    ``P_0``): the back-off of a chance constraint on the outputs."""
    gains.require("prediction_std", "P")
    A, B, P = rom.A, rom.B, gains.P
    N = rom.N
    prior = np.empty_like(P[:N])
    prior[0] = P[0]
    prior[1:] = A[:N - 1] @ P[:N - 1] @ np.swapaxes(A[:N - 1], 1, 2) + B[:N - 1] @ W @ np.swapaxes(B[:N - 1], 1, 2)
    var = np.einsum("kzr,krs,kzs->kz", C_z[:N], prior, C_z[:N])
    return np.sqrt(np.maximum(var, 0.0))


# The dual's regularization, relative to its Hessian's largest diagonal entry: the primal
# constraints are then met up to eps * lambda (a relative 1e-9 of the move's scale).
_DUAL_EPS = 1e-6


class OutputMPC(MPCController):
    """:class:`MPCController` with soft bounds on the performance outputs (:class:`OutputBounds`).

    Each step's problem is ``min J/2 + penalty sum_i max(0, a_i' U - b_i)`` over the output rows
    and ``lower <= U <= upper`` (hard) on the moves; it is solved through its dual, a box QP in
    the multipliers ``lambda`` (``0 <= lambda_i <= penalty`` on the output rows: the exact
    penalty's dual; ``>= 0`` on the moves' bounds)::

        min 0.5 lambda' (A H^{-1} A' + eps I) lambda + (A H^{-1} g + b)' lambda,
        U = -H^{-1} (g + A' lambda),

    by the same batched :class:`BoxQP` (every run's problem shares ``A H^{-1} A'``), then ``U``
    clipped to the moves' bounds. Always feasible: the dual box is never empty.
    """

    def __init__(self, rom: ROM, gains: Gains, R: np.ndarray, bounds: tuple[np.ndarray, np.ndarray], horizon: int,
                 max_iter: int, tol: float, outputs: OutputBounds) -> None:
        super().__init__(rom, gains, R, bounds, horizon, max_iter, tol)
        A, B = rom.A, rom.B
        N, r, n_u = rom.N, rom.r, rom.n_u
        H = min(int(horizon), N)
        n_z = outputs.C_z.shape[1]
        self.dual: list[BoxQP | None] = []
        self.maps: list[tuple] = []
        self.violations = 0
        for k in range(N):
            Hk = min(H, N - k)
            n = Hk * n_u
            # z_{k+s} - z_nom = Gz da_hat + Ez U, s = 0 .. Hk-1 (prediction of the ROM)
            Gz = np.zeros((Hk, n_z, r))
            Ez = np.zeros((Hk, n_z, n))
            Phi = np.eye(r)                  # da_{k+s} = Phi da_hat + Psi U
            Psi = np.zeros((r, n))
            for s in range(Hk):
                i = k + s
                Gz[s] = outputs.C_z[i] @ Phi
                Ez[s] = outputs.C_z[i] @ Psi
                if outputs.D_z is not None:
                    Ez[s][:, s * n_u:(s + 1) * n_u] += outputs.D_z[i]
                Psi = A[i] @ Psi
                Psi[:, s * n_u:(s + 1) * n_u] += B[i]
                Phi = A[i] @ Phi
            rows_A, rows_G, rows_b, caps = [], [], [], []
            for s in range(Hk):
                if not outputs.active[k + s]:
                    continue
                zn = outputs.z_nominal[k + s]
                back = 0.0 if outputs.margin is None else outputs.margin[k + s]
                for side, bound in ((1.0, outputs.upper), (-1.0, outputs.lower)):
                    if bound is None:
                        continue
                    bound = bound - side * back
                    # rows the moves cannot change (z_k without a direct term) are left out
                    keep = np.isfinite(bound) & np.any(Ez[s] != 0, axis=1)
                    rows_A.append(side * Ez[s][keep])
                    rows_G.append(side * Gz[s][keep])            # b = side (bound - zn) - side Gz da
                    rows_b.append(side * (bound - zn)[keep])
                    caps.append(np.full(int(keep.sum()), outputs.penalty))
            if not rows_A:
                self.dual.append(None)
                self.maps.append(())
                continue
            lo, up = self.lower[k], self.upper[k]
            for side, bound in ((1.0, up), (-1.0, lo)):
                keep = np.isfinite(bound)
                rows_A.append(side * np.eye(n)[keep])
                rows_G.append(np.zeros((int(keep.sum()), r)))
                rows_b.append(side * bound[keep])
                caps.append(np.full(int(keep.sum()), np.inf))
            Am, Gm, b0, cap = (np.concatenate(x) for x in (rows_A, rows_G, rows_b, caps))
            if self.rate:   # the outputs do not depend on the move applied last
                Gm = np.concatenate([Gm, np.zeros((Gm.shape[0], n_u))], axis=1)
            Hinv = self.qp[k].Hinv
            AHi = Am @ Hinv
            M = AHi @ Am.T
            M = 0.5 * (M + M.T)
            M[np.diag_indices_from(M)] += _DUAL_EPS * max(float(np.max(np.diag(M))), 1e-300)
            self.dual.append(BoxQP(M))
            # dual linear term c = A H^{-1} g + b = (A H^{-1} F_k - Gm) da_hat + b0
            self.maps.append((np.ascontiguousarray(AHi @ self.F[k] - Gm), b0, cap, np.ascontiguousarray(Am.T),
                              int(outputs.active[k])))

    def control(self, k: int) -> np.ndarray:
        if self.dual[k] is None:
            return super().control(k)
        P, b0, cap, At, _ = self.maps[k]
        x = self.state()
        g = rows_times(x, self.F[k])
        c = rows_times(x, P) + b0
        res = self.dual[k].solve(c, np.zeros_like(cap), cap, max_iter=self.max_iter, tol=self.tol)
        U = -rows_times(g + rows_times(res.x, At), self.qp[k].Hinv)
        U = np.clip(U, self.lower[k], self.upper[k])
        self.plan = U
        self.last = res
        du = U[:, :self.n_u].copy()
        on_bound = (du == self.lower[k][:self.n_u]) | (du == self.upper[k][:self.n_u])
        self.counters.add(res, np.any(on_bound, axis=1))
        return du


class RateLimitMPC(MPCController):
    """:class:`MPCController` that also holds the task's rate limit ``|u_i - u_{i-1}| <= limit``
    (``i >= 1``, ``u_i = u_nominal_i + du_i``; the move before the horizon's first is the one
    applied last), for moves without bounds of their own.

    The QP is posed in the moves' changes ``v_s = du_{k+s} - du_{k+s-1}`` (``du_{k-1}`` the move
    applied last, ``p``): ``U = T v + E p`` with ``T`` the block lower-triangular matrix of ones
    (cumulative sums) and ``E = 1 (x) I``, so the limit is a box on ``v``,
    ``-limit - dn_i <= v_s <= limit - dn_i`` (``dn_i = u_nominal_i - u_nominal_{i-1}``), and the
    same batched :class:`BoxQP` solves it exactly (``Hess_v = T' Hess T``,
    ``g_v = T' (F x + Hess E p)``). The QP's state is ``[da_hat_k; du_{k-1}]``.

    Parameters
    ----------
    rom, gains, R, horizon, max_iter, tol : as :class:`MPCController` (no bounds on the moves)
    limit : (n_u,) the largest ``|u_i - u_{i-1}|`` per input (``inf``: none)
    du_nominal : (N, n_u) the nominal's own moves (row 0 unused)
    """

    def __init__(self, rom: ROM, gains: Gains, R: np.ndarray, horizon: int, max_iter: int, tol: float,
                 limit: np.ndarray, du_nominal: np.ndarray) -> None:
        N, r, n_u = rom.N, rom.r, rom.n_u
        free = np.full(n_u, np.inf)
        super().__init__(rom, gains, R, (-free, free), horizon, max_iter, tol)
        limit = check.array("RateLimitMPC", "limit", limit, (n_u,))
        du_nominal = check.array("RateLimitMPC", "du_nominal", du_nominal, (N, n_u))
        if np.any(np.isnan(limit)) or np.any(limit <= 0):
            raise ValueError("RateLimitMPC: limit must be > 0 (inf: none)")
        if not self.rate:   # the move applied last enters the limit only (not the cost): zero columns of F
            self.rate = True
            self.F = [np.concatenate([F, np.zeros((F.shape[0], n_u))], axis=1) for F in self.F]
        for k in range(N):
            n = self.F[k].shape[0]
            Hk = n // n_u
            T = np.kron(np.tril(np.ones((Hk, Hk))), np.eye(n_u))
            E = np.kron(np.ones((Hk, 1)), np.eye(n_u))
            Hess = self.qp[k].H
            F = T.T @ self.F[k]
            F[:, r:] += T.T @ Hess @ E
            try:
                self.qp[k] = BoxQP(T.T @ Hess @ T)
            except NumericalError as err:
                raise NumericalError(f"RateLimitMPC: breakdown at k={k}: the Hessian in the moves' changes: {err}") \
                    from None
            self.F[k] = np.ascontiguousarray(F)
            steps = np.arange(k, k + Hk)
            lim = np.where(steps[:, None] >= 1, limit[None, :], np.inf)
            self.lower[k] = (-lim - du_nominal[steps]).ravel()
            self.upper[k] = (lim - du_nominal[steps]).ravel()

    def control(self, k: int) -> np.ndarray:
        """First moves ``du_k = du_{k-1} + v_0`` of every run's QP, within the rate limit."""
        x = self.state()
        g = rows_times(x, self.F[k])
        res = self.qp[k].solve(g, self.lower[k], self.upper[k], None, max_iter=self.max_iter, tol=self.tol)
        v = res.x.reshape(res.x.shape[0], -1, self.n_u)
        self.plan = (np.cumsum(v, axis=1) + self.du_last[:, None, :]).reshape(res.x.shape[0], -1)
        self.last = res
        du = self.plan[:, :self.n_u].copy()
        on_bound = (res.x[:, :self.n_u] == self.lower[k][:self.n_u]) | (res.x[:, :self.n_u] == self.upper[k][:self.n_u])
        self.counters.add(res, np.any(on_bound, axis=1))
        return du
