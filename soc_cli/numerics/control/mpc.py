"""Receding-horizon constrained LQ control (MPC) on the ROM, batched over Monte Carlo runs.

At step ``k`` every run solves, from its Kalman estimate ``da_hat_k`` (DESIGN.md eq. (k_1)),

    min  sum_{i=k}^{k+H-1} (da_i' Q_i da_i + du_i' R_i du_i) + da_{k+H}' S_{k+H} da_{k+H}
    s.t. da_{i+1} = A_i da_i + B_i du_i,  da_k = da_hat_k,  lower_i <= du_i <= upper_i,

with ``H = min(horizon, N - k)``, and applies the first move. The terminal weight is the LQR
cost-to-go ``S`` of :func:`~soc_cli.numerics.control.lqg.lqr_gains`, so with no bound active the move
is the LQR move ``-L_k da_hat_k`` exactly (dynamic programming). Condensed in the moves
``U = (du_k, ..., du_{k+H-1})`` the problem is a box-constrained QP

    min 0.5 U' H_k U + (F_k da_hat_k)' U    s.t.  lower <= U <= upper,

whose Hessian ``H_k`` and linear map ``F_k`` depend on ``k`` only; they are formed once.

The box QPs of all runs share ``H_k`` and are solved together by :class:`BoxQP`: the
unconstrained minimizer, then a primal-dual active-set (semismooth Newton) iteration with a
primal active-set fallback. Every row-wise product goes through
:func:`~soc_cli.numerics.control.lqg.rows_times` and every row stops on its own test, so a run's moves
are bit-identical whatever batch (of a multiple of :data:`~soc_cli.numerics.control.lqg.TILE` runs)
it is simulated in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_triangular

from soc_cli.errors import NumericalError

from .. import validation as check
from ..linear import ROM, Gains
from .lqg import kalman_step, rows_times, rows_times_at

__all__ = ["BoxQP", "BoxQPResult", "solve_box_qp", "condense", "MPCController", "MPCCounters"]

# Primal-dual active-set iterations a row may take before it falls back to the primal
# active-set method. On the MPC's QPs PDAS takes 1.4-1.8 iterations on average where a bound is
# active, at most 7 (ADMM with a cached factorization needs ~180 to reach tol = 1e-8); it can
# cycle when H is not an M-matrix, which the fallback cannot.
_PDAS_ITER = 10

_TINY = np.finfo(float).tiny


@dataclass(frozen=True)
class BoxQPResult:
    """What :meth:`BoxQP.solve` returns for a batch of ``R`` problems in ``n`` unknowns.

    Attributes
    ----------
    x : ndarray, shape (R, n)
        The solutions, inside the bounds (exactly).
    iterations : ndarray of int, shape (R,)
        Equality-constrained solves per row; 0 where the unconstrained minimizer is feasible.
    converged : ndarray of bool, shape (R,)
        ``residual <= tol``.
    residual : ndarray, shape (R,)
        Relative KKT residual of ``x`` (see :meth:`BoxQP.residual`).
    constrained : ndarray of bool, shape (R,)
        The unconstrained minimizer violates a bound (the row needed iterations).
    """

    x: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    residual: np.ndarray
    constrained: np.ndarray


class BoxQP:
    """Batched solver of ``min 0.5 x'Hx + g_r'x  s.t.  lower_r <= x <= upper_r`` for rows ``r``.

    All rows share the Hessian; its inverse is formed once here (Cholesky), so a solve costs a
    few batched products with ``H`` and ``H^{-1}`` plus, per iteration and row, one dense solve
    of the size of the row's active set.

    Algorithm (per row; rows are vectorized and stop independently):

    1. ``x_u = -H^{-1} g``; if it is feasible it is returned (exact to round-off).
    2. Primal-dual active set (Hintermueller, Ito & Kunisch, SIAM J. Optim. 13 (2003), a
       semismooth Newton method). On the active sets ``A_l``, ``A_u`` the equality-constrained
       minimizer comes from the Schur complement on the active set,
       ``(H^{-1})_AA nu_A = (x_u - bound)_A``, ``x = x_u - H^{-1} nu`` (``nu`` the multiplier
       of ``Hx + g + nu = 0``); the next sets are ``A_u = {z > upper}``, ``A_l = {z < lower}``
       for ``z = x - (Hx + g) / d``, ``d = diag(H)``. The first sets are the bounds ``x_u``
       violates, or those of ``z`` at the warm start ``x0``. A row stops when its minimizer is
       feasible and its multipliers' sign violation ``|x - clip(z)|`` is below
       ``tol / 2`` relative (its sets would not change): the KKT point up to round-off.
    3. Rows still running after a few PDAS iterations (PDAS can cycle when ``H`` is not an
       M-matrix) continue with the primal active-set method (Nocedal & Wright, Algorithm
       16.3): one bound added or dropped per iteration, finite termination.

    The returned residual is recomputed from the returned ``x`` (:meth:`residual`).

    Parameters
    ----------
    H : ndarray, shape (n, n)
        Symmetric positive definite Hessian (symmetrized here).

    Raises
    ------
    ValueError
        ``H`` is not square.
    NumericalError
        ``H`` is not finite or not positive definite.
    """

    def __init__(self, H: np.ndarray) -> None:
        H = np.asarray(H, dtype=float)
        if H.ndim != 2 or H.shape[0] != H.shape[1] or H.shape[0] < 1:
            raise ValueError(f"BoxQP: H must have shape (n, n) with n >= 1, found {H.shape}")
        if not np.all(np.isfinite(H)):
            raise NumericalError("BoxQP: H is not finite")
        H = 0.5 * (H + H.T)
        try:
            c = np.linalg.cholesky(H)
        except np.linalg.LinAlgError:
            w = np.linalg.eigvalsh(H)
            raise NumericalError(
                f"BoxQP: H is not positive definite (min eigenvalue {w[0]:.3g}, max {w[-1]:.3g})"
            ) from None
        c_inv = solve_triangular(c, np.eye(H.shape[0]), lower=True)
        Hinv = c_inv.T @ c_inv
        self.H = H
        self.Hinv = 0.5 * (Hinv + Hinv.T)
        self._Hinv_flat = self.Hinv.ravel()
        self.d = np.diag(H).copy()
        self.n = H.shape[0]

    # -- public ---------------------------------------------------------------------------

    def solve(
        self,
        g: np.ndarray,
        lower: np.ndarray,
        upper: np.ndarray,
        x0: np.ndarray | None = None,
        *,
        max_iter: int = 200,
        tol: float = 1e-8,
    ) -> BoxQPResult:
        """Solve the ``R`` box QPs.

        Parameters
        ----------
        g : ndarray, shape (R, n)
            Linear terms, one row per problem.
        lower, upper : ndarray, shape (R, n) or (n,)
            Bounds (``-inf`` / ``+inf`` allowed), ``lower <= upper``.
        x0 : ndarray, shape (R, n), optional
            Warm start (e.g. the previous solution shifted), clipped to the bounds: PDAS's
            first active sets are the sides of ``z = x0 - (H x0 + g) / d``. Without it they
            are the bounds the unconstrained minimizer violates.
        max_iter : int
            Equality-constrained solves per row at most.
        tol : float
            Relative KKT residual at which a row stops.

        Returns
        -------
        BoxQPResult
        """
        n = self.n
        g = np.asarray(g, dtype=float)
        if g.ndim != 2 or g.shape[1] != n:
            raise ValueError(f"BoxQP.solve: g must have shape (R, {n}), found {g.shape}")
        R = g.shape[0]
        lower = self._bound("lower", lower, R)
        upper = self._bound("upper", upper, R)
        if not np.all(np.isfinite(g)):
            raise NumericalError("BoxQP.solve: g is not finite")
        if np.any(np.isnan(lower)) or np.any(np.isnan(upper)) or np.any(lower > upper):
            raise ValueError("BoxQP.solve: the bounds must satisfy lower <= upper (no NaN)")
        if x0 is not None:
            x0 = np.asarray(x0, dtype=float)
            if x0.shape != (R, n):
                raise ValueError(f"BoxQP.solve: x0 must have shape ({R}, {n}), found {x0.shape}")
        if not (isinstance(max_iter, (int, np.integer)) and max_iter >= 1):
            raise ValueError(f"BoxQP.solve: max_iter must be an integer >= 1, found {max_iter!r}")
        if not tol > 0:
            raise ValueError(f"BoxQP.solve: tol must be > 0, found {tol!r}")

        x = -rows_times(g, self.Hinv)
        constrained = np.any((x < lower) | (x > upper), axis=1)
        iterations = np.zeros(R, dtype=int)
        idx = np.flatnonzero(constrained)
        if idx.size:
            x[idx], iterations[idx] = self._iterate(
                idx, x[idx], g[idx], _rows(lower, idx), _rows(upper, idx),
                None if x0 is None else x0[idx], max_iter, tol,
            )
        residual = self.residual(x, g, lower, upper)
        return BoxQPResult(x, iterations, residual <= tol, residual, constrained)

    def residual(self, x: np.ndarray, g: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
        """Relative KKT residual of feasible iterates ``x (R, n)``: ``(R,)``.

        The natural residual of the diagonally scaled problem,
        ``max_i |x_i - clip(x_i - (Hx + g)_i / H_ii, lower_i, upper_i)|``, divided by
        ``max(max_i |x_i|, max_i |g_i / H_ii|)``; zero exactly at a KKT point.
        ``lower``, ``upper`` are ``(R, n)`` or ``(n,)``.
        """
        G = rows_times(x, self.H) + g
        r = np.abs(x - np.clip(x - G / self.d, lower, upper)).max(axis=1)
        scale = np.maximum(np.abs(x).max(axis=1), np.abs(g / self.d).max(axis=1))
        return r / np.maximum(scale, _TINY)

    # -- internals -----------------------------------------------------------------------

    def _bound(self, name: str, b: object, R: int) -> np.ndarray:
        """A bound as given, ``(n,)`` (shared by all rows) or ``(R, n)``."""
        b = np.asarray(b, dtype=float)
        if b.shape != (self.n,) and b.shape != (R, self.n):
            raise ValueError(
                f"BoxQP.solve: {name} must have shape ({R}, {self.n}) or ({self.n},), found {b.shape}"
            )
        return b

    def _equality(self, idx, x_u, st, lo, up):
        """Minimizers of the rows ``idx (m,)`` of the batch on their active sets ``st (m, n)``.

        With ``A`` the active set and ``b_A`` its bounds: ``(H^{-1})_AA nu_A = (x_u - b)_A``,
        ``x = x_u - H^{-1} nu``, ``x_A = b_A`` (``nu`` the multiplier of ``Hx + g + nu = 0``).
        Rows are grouped by the size of their active set, one batched LAPACK solve per size
        (each matrix its own call), so a row's bits depend on its own data only.

        Returns ``x (m, n)`` and the active entries (:class:`_Active`).
        """
        m, n = x_u.shape
        rows, cols = np.nonzero(st)
        bound = np.where(st[rows, cols] < 0, _at(lo, rows, cols), _at(up, rows, cols))
        counts = np.bincount(rows, minlength=m)
        starts = np.cumsum(counts) - counts
        nu_a = np.empty(rows.size)
        order = np.argsort(counts, kind="stable")
        for sel in np.split(order, np.flatnonzero(np.diff(counts[order])) + 1):
            k = counts[sel[0]]
            if k == 0:
                continue
            ent = (starts[sel][:, None] + np.arange(k)).ravel()
            c = cols[ent].reshape(sel.size, k)
            T = self._Hinv_flat[c[:, :, None] * n + c[:, None, :]]
            rhs = x_u[rows[ent], cols[ent]] - bound[ent]
            nu_a[ent] = np.linalg.solve(T, rhs.reshape(sel.size, k, 1)).ravel()
        nu = np.zeros((m, n))
        nu[rows, cols] = nu_a
        x = x_u - rows_times_at(nu, idx, self.Hinv)
        x[rows, cols] = bound
        return x, _Active(rows, cols, bound, nu_a, starts, counts)

    def _dual(self, a, lo, up):
        """On the active entries: the PDAS side of ``z = x - G/d = bound + nu/d`` (int8) and
        ``|bound - clip(z)|``, the sign violation of the multiplier in units of x."""
        z = a.bound + a.nu / self.d[a.cols]
        la, ua = _at(lo, a.rows, a.cols), _at(up, a.rows, a.cols)
        return (z > ua).astype(np.int8) - (z < la), np.abs(a.bound - np.clip(z, la, ua))

    def _iterate(self, idx, x_u, g, lo, up, x0, max_iter, tol):
        """PDAS, then primal active set, on the batch's rows ``idx (m,)``: ``x (m, n), its (m,)``.

        ``x_u`` (m, n) are their unconstrained minimizers, ``lo``, ``up`` (m, n) or (n,). The
        active sets are one array ``st``: -1 on the lower bound, +1 on the upper, 0 free. Each
        phase works on the compacted arrays of its live rows. A row stops when its minimizer
        is feasible and the sign violation of its multipliers is at most ``0.5 tol scale``
        (half of tol is left for the round-off of the final residual).
        """
        d = self.d
        g_scale = np.abs(g / d).max(axis=1)
        if x0 is None:
            st = _side(x_u, lo, up)
        else:
            xk = np.clip(x0, lo, up)
            st = _side(xk - (rows_times_at(xk, idx, self.H) + g) / d, lo, up)
        its = np.zeros(idx.size, dtype=int)
        out = np.empty_like(x_u)

        def limit(pos, x):
            return 0.5 * tol * np.maximum(np.maximum(np.abs(x).max(axis=1), g_scale[pos]), _TINY)

        # Primal-dual active set: the next active sets are the sides of z = x - G/d; a row
        # whose sets would not change has converged.
        pos, xu, l_, u_ = np.arange(idx.size), x_u, lo, up
        cap = min(max_iter, _PDAS_ITER)
        it = 0
        primal = []
        while pos.size:
            it += 1
            x, a = self._equality(idx[pos], xu, st, l_, u_)
            side, wrong = self._dual(a, l_, u_)
            new = _side(x, l_, u_)                      # free coordinates: the violated bounds
            feasible = ~np.any(new, axis=1)
            new[a.rows, a.cols] = side
            worst = np.zeros(pos.size)
            some = a.counts > 0
            worst[some] = np.maximum.reduceat(wrong, a.starts[some]) if wrong.size else 0.0
            ok = feasible & (worst <= limit(pos, x))
            its[pos] = it
            stop = ok | (it >= cap)
            out[pos[stop]] = np.clip(x[stop], _rows(l_, stop), _rows(u_, stop))
            primal.append(pos[stop & ~ok])
            keep = ~stop
            pos, st, xu, l_, u_ = pos[keep], new[keep], xu[keep], _rows(l_, keep), _rows(u_, keep)

        # Primal active set (Nocedal & Wright, Algorithm 16.3) from the clipped PDAS iterate:
        # one bound added (the first one a step to the minimizer meets) or dropped (the worst
        # multiplier) per iteration.
        pos = np.sort(np.concatenate(primal))
        pos = pos[its[pos] < max_iter]
        xu, l_, u_, xc = x_u[pos], _rows(lo, pos), _rows(up, pos), out[pos]
        st = (xc == u_).astype(np.int8)
        st[xc == l_] = -1
        while pos.size:
            its[pos] += 1
            x, a = self._equality(idx[pos], xu, st, l_, u_)
            step = x - xc
            with np.errstate(divide="ignore", invalid="ignore"):
                ratio = np.where(step < 0, (l_ - xc) / step, np.where(step > 0, (u_ - xc) / step, np.inf))
            ratio[a.rows, a.cols] = np.inf
            rr = np.arange(pos.size)
            j = np.argmin(ratio, axis=1)
            alpha = ratio[rr, j]
            blocked = alpha < 1.0
            xc = np.where(blocked[:, None], xc + np.where(blocked, alpha, 0.0)[:, None] * step, x)
            b, jb = rr[blocked], j[blocked]
            down = step[b, jb] < 0
            xc[b, jb] = np.where(down, _at(l_, b, jb), _at(u_, b, jb))
            xc = np.clip(xc, l_, u_)
            wrong = np.zeros_like(x)
            wrong[a.rows, a.cols] = self._dual(a, l_, u_)[1]
            st[b, jb] = np.where(down, -1, 1)
            drop = np.argmax(wrong, axis=1)
            ok = ~blocked & (wrong[rr, drop] <= limit(pos, xc))
            f = rr[~blocked & ~ok]
            st[f, drop[f]] = 0
            out[pos] = xc
            keep = ~ok & (its[pos] < max_iter)
            pos, st, xu, xc = pos[keep], st[keep], xu[keep], xc[keep]
            l_, u_ = _rows(l_, keep), _rows(u_, keep)
        return out, its


@dataclass(frozen=True)
class _Active:
    """The active entries of a batch of rows, in row-major order: ``rows``, ``cols``, their
    ``bound`` and multiplier ``nu``; per row the first entry ``starts`` and the ``counts``."""

    rows: np.ndarray
    cols: np.ndarray
    bound: np.ndarray
    nu: np.ndarray
    starts: np.ndarray
    counts: np.ndarray


def _side(z: np.ndarray, lo: np.ndarray, up: np.ndarray) -> np.ndarray:
    """-1 where ``z`` is below ``lo``, +1 above ``up``, else 0 (int8): PDAS's active sets."""
    return (z > up).astype(np.int8) - (z < lo)


def _rows(b: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """The rows ``rows`` (indices or a mask) of a bound ``(R, n)``; a shared bound ``(n,)`` as it is."""
    return b if b.ndim == 1 else b[rows]


def _at(b: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Entries ``(rows, cols)`` of a bound ``(R, n)`` or ``(n,)``."""
    return b[cols] if b.ndim == 1 else b[rows, cols]


def solve_box_qp(
    H: np.ndarray,
    g: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    x0: np.ndarray | None = None,
    *,
    max_iter: int = 200,
    tol: float = 1e-8,
) -> BoxQPResult:
    """``R`` box QPs ``min 0.5 x'Hx + g_r'x, lower_r <= x <= upper_r``; see :class:`BoxQP`.

    Parameters
    ----------
    H : ndarray, shape (n, n)
        Symmetric positive definite.
    g : ndarray, shape (R, n)
    lower, upper : ndarray, shape (R, n) or (n,)
        May hold ``-inf`` / ``+inf``.
    x0 : ndarray, shape (R, n), optional
        Warm start.
    max_iter, tol : see :meth:`BoxQP.solve`.

    Returns
    -------
    BoxQPResult
    """
    return BoxQP(H).solve(g, lower, upper, x0, max_iter=max_iter, tol=tol)


def condense(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, S_end: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Condensed Hessian and linear map of a horizon's LQ cost, for a stack of horizons.

    For ``da_{s+1} = A_s da_s + B_s du_s`` (``s = 0 .. H-1``) and
    ``J = sum_{s<H} (da_s' Q_s da_s + du_s' R_s du_s) + da_H' S_end da_H``,
    ``J / 2 = 0.5 U' Hess U + (F da_0)' U + const`` in ``U = (du_0, ..., du_{H-1})``.
    With ``P_H = S_end``, ``P_s = Q_s + A_s' P_{s+1} A_s`` (the cost-to-go of the free
    system), ``V_j = P_{j+1} B_j`` and ``Phi(t, s) = A_{t-1} ... A_s``:

        Hess_ij = R_j delta_ij + B_i' Phi(j+1, i+1)' V_j     (i <= j),
        F_j     = V_j' Phi(j+1, 0),

    both from one backward sweep of ``Z_j <- A_s' Z_j``: ``O(H r^3 + H^2 r^2 n_u)`` flops per
    horizon, no stacked prediction matrices.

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
    Z = np.zeros(lead + (r, n))     # columns of block j: Phi(j+1, s)' V_j, j >= s
    for s in range(H - 1, -1, -1):
        blk = slice(s * n_u, (s + 1) * n_u)
        Z[..., blk] = V[s]
        Hess[..., blk, s * n_u:] = T(B[s], -1, -2) @ Z[..., s * n_u:]
        Hess[..., blk, blk] += R[s]
        Z[..., s * n_u:] = T(A[s], -1, -2) @ Z[..., s * n_u:]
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


class MPCController:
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
        step ``k``'s problem (``Q[N]``, the terminal weight, is ``S[N]``).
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
        gains.require(name, "S", "Q")
        A, B, C, K, S = rom.A, rom.B, rom.C, gains.K, gains.S
        N, r, n_u = rom.N, rom.r, rom.n_u
        Q = gains.Q[:N]
        R = check.per_step(name, "R", R, N, (n_u, n_u))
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
        self.max_iter, self.tol = int(max_iter), float(tol)
        self.warm_start = bool(warm_start)
        # The full horizons in one batched condensing, then the shrinking ones near the end.
        H = min(int(horizon), N)
        full = N - H + 1
        Hess_full, F_full = condense(*([X[s:s + full] for s in range(H)] for X in (A, B, Q, R)), S[H:])
        self.qp: list[BoxQP] = []
        self.F: list[np.ndarray] = []       # (H_k n_u, r): g = F_k da_hat
        self.lower: list[np.ndarray] = []   # (H_k n_u,) the horizon's bounds, stacked
        self.upper: list[np.ndarray] = []
        for k in range(N):
            Hess, F = (Hess_full[k], F_full[k]) if k < full else condense(A[k:], B[k:], Q[k:], R[k:], S[N])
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
        self.plan: np.ndarray | None = None
        self.last: BoxQPResult | None = None
        self.counters = MPCCounters()

    def reset(self, runs: int) -> None:
        self.da_hat = np.zeros((runs, self.A.shape[1]))
        self.plan = None
        self.last = None

    def control(self, k: int) -> np.ndarray:
        """First moves ``du_k (R, n_u)`` of every run's QP, inside the bounds."""
        g = rows_times(self.da_hat, self.F[k])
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
