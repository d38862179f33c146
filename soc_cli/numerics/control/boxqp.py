"""A batched solver of box-constrained QPs that share their Hessian.

``min 0.5 x'Hx + g_r'x  s.t.  lower_r <= x <= upper_r`` for many rows ``r`` at once (the MPC's
problems of all Monte Carlo runs at one step, :mod:`~soc_cli.numerics.control.mpc`): the
unconstrained minimizer, then a primal-dual active-set (semismooth Newton) iteration with a
primal active-set fallback. Every row-wise product goes through
:func:`~soc_cli.numerics.batching.rows_times` (or ``rows_times_at``) and every row stops on its
own test, so a row's solution is bit-identical whatever batch (of a multiple of
:data:`~soc_cli.numerics.batching.TILE` rows) it is solved in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_triangular

from soc_cli.errors import NumericalError

from ..batching import rows_times, rows_times_at

__all__ = ["BoxQP", "BoxQPResult", "solve_box_qp"]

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
        if x0 is None:
            st = _side(x_u, lo, up)
        else:
            xk = np.clip(x0, lo, up)
            st = _side(xk - (rows_times_at(xk, idx, self.H) + g) / d, lo, up)
        rows = _Rows(idx, x_u, lo, up, np.abs(g / d).max(axis=1), tol, np.zeros(idx.size, dtype=int),
                     np.empty_like(x_u))
        pos = self._pdas(rows, st, min(max_iter, _PDAS_ITER))
        self._primal_active_set(rows, pos[rows.its[pos] < max_iter], max_iter)
        return rows.out, rows.its

    def _pdas(self, rows: "_Rows", st: np.ndarray, cap: int) -> np.ndarray:
        """Primal-dual active set from the sets ``st (m, n)``, at most ``cap`` iterations a row:
        the next active sets are the sides of ``z = x - G/d``; a row whose sets would not change
        has converged. Writes ``rows.out`` (clipped) and ``rows.its``; returns the positions
        (ascending) of the rows that stopped on ``cap`` unconverged."""
        pos, xu, l_, u_ = np.arange(rows.idx.size), rows.x_u, rows.lo, rows.up
        it = 0
        primal = []
        while pos.size:
            it += 1
            x, a = self._equality(rows.idx[pos], xu, st, l_, u_)
            side, wrong = self._dual(a, l_, u_)
            new = _side(x, l_, u_)                      # free coordinates: the violated bounds
            feasible = ~np.any(new, axis=1)
            new[a.rows, a.cols] = side
            worst = np.zeros(pos.size)
            some = a.counts > 0
            worst[some] = np.maximum.reduceat(wrong, a.starts[some]) if wrong.size else 0.0
            ok = feasible & (worst <= rows.limit(pos, x))
            rows.its[pos] = it
            stop = ok | (it >= cap)
            rows.out[pos[stop]] = np.clip(x[stop], _rows(l_, stop), _rows(u_, stop))
            primal.append(pos[stop & ~ok])
            keep = ~stop
            pos, st, xu, l_, u_ = pos[keep], new[keep], xu[keep], _rows(l_, keep), _rows(u_, keep)
        return np.sort(np.concatenate(primal))

    def _primal_active_set(self, rows: "_Rows", pos: np.ndarray, max_iter: int) -> None:
        """Primal active set (Nocedal & Wright, Algorithm 16.3) on the rows at ``pos`` from their
        clipped iterates ``rows.out``: one bound added (the first one a step to the minimizer
        meets) or dropped (the worst multiplier) per iteration, until ``max_iter`` in all."""
        xu, l_, u_, xc = rows.x_u[pos], _rows(rows.lo, pos), _rows(rows.up, pos), rows.out[pos]
        its, out = rows.its, rows.out
        st = (xc == u_).astype(np.int8)
        st[xc == l_] = -1
        while pos.size:
            its[pos] += 1
            x, a = self._equality(rows.idx[pos], xu, st, l_, u_)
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
            ok = ~blocked & (wrong[rr, drop] <= rows.limit(pos, xc))
            f = rr[~blocked & ~ok]
            st[f, drop[f]] = 0
            out[pos] = xc
            keep = ~ok & (its[pos] < max_iter)
            pos, st, xu, xc = pos[keep], st[keep], xu[keep], xc[keep]
            l_, u_ = _rows(l_, keep), _rows(u_, keep)


@dataclass(frozen=True)
class _Rows:
    """The constrained rows of one :meth:`BoxQP.solve`: their positions ``idx (m,)`` in the batch,
    unconstrained minimizers ``x_u (m, n)``, bounds ``lo``, ``up`` ((m, n) or (n,)), the scale
    ``g_scale (m,)`` of their linear terms and ``tol``; the iterations ``its (m,)`` and results
    ``out (m, n)`` the two phases write."""

    idx: np.ndarray
    x_u: np.ndarray
    lo: np.ndarray
    up: np.ndarray
    g_scale: np.ndarray
    tol: float
    its: np.ndarray
    out: np.ndarray

    def limit(self, pos: np.ndarray, x: np.ndarray) -> np.ndarray:
        """The stopping threshold of the rows at ``pos`` with iterates ``x``: ``0.5 tol scale``."""
        return 0.5 * self.tol * np.maximum(np.maximum(np.abs(x).max(axis=1), self.g_scale[pos]), _TINY)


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
