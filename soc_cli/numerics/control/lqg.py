"""Time-varying LQR and Kalman filter on a (reduced-order) linear model.

Implements the recursions of docs/design.md, "Conventions of the linear stages" (the standard,
correct forms of the method paper's Appendix B, eqs. (r_1)-(k_3); the paper's text drops a
transpose in (r_2) and mixes filtered and predicted covariances in (k_2)). The model is

    da_{k+1} = A_k da_k + B_k (du_k + w_k),   dy_k = C_k da_k + v_k,

with ``w_k ~ N(0, W)``, ``v_k ~ N(0, V)`` (paper eq. (rom)). Shapes: ``A`` (N, r, r),
``B`` (N, r, n_u), ``C`` (N+1, n_y, r). The matrices may carry zero-padded rows and columns
(a time-varying order stored at the largest order ``r``); with ``R > 0`` and ``V > 0`` every
step stays well defined and the padded coordinates stay exactly zero.

Breakdowns (non-finite values, a singular ``R + B'SB`` or innovation covariance, an
indefinite ``S`` or ``P``) raise :class:`~soc_cli.errors.NumericalError` naming the routine,
the time step, the quantity and a hint; wrong shapes raise ``ValueError``.
"""

from __future__ import annotations

from typing import Callable, Union

import numpy as np
from scipy.linalg import LinAlgError, cho_factor, cho_solve

from soc_cli.errors import NumericalError

from .. import validation as check
from ..batching import rows_times

__all__ = ["InitialMeasurement", "kalman_gains", "kalman_step", "lqr_gains"]

# Relative tolerance on the most negative eigenvalue of a covariance or cost-to-go matrix.
# The Riccati updates subtract two PSD terms of size ~scale; round-off leaves negative
# eigenvalues of order eps * cond * scale, so 1e-8 flags only genuine indefiniteness.
_PSD_TOL = 1e-8

_LQR = "LQR (lqr_gains)"
_KF = "Kalman filter (kalman_gains)"


def _check_psd(routine: str, k: int, name: str, X: np.ndarray, scale: float, hint: str) -> None:
    """``NumericalError`` unless the symmetric ``X`` is finite and PSD up to ``_PSD_TOL * scale``."""
    if not np.all(np.isfinite(X)):
        raise NumericalError(f"{routine}: breakdown at k={k}: {name} is not finite; {hint}")
    if not X.size:
        return
    shift = _PSD_TOL * scale
    if shift > 0:
        # X + shift I has a Cholesky factor iff min eig(X) > -shift (up to round-off at that
        # edge): 3-4x cheaper than the eigenvalues, which are computed only to name a failure.
        try:
            cho_factor(X + shift * np.eye(X.shape[0]), lower=True, check_finite=False)
            return
        except LinAlgError:
            pass
    w_min = float(np.linalg.eigvalsh(X)[0])
    if w_min < -shift:
        raise NumericalError(
            f"{routine}: breakdown at k={k}: {name} is indefinite (min eigenvalue {w_min:.3g}, "
            f"scale {scale:.3g}); {hint}"
        )


def _factor_pd(routine: str, k: int, name: str, G: np.ndarray, hint: str):
    """Cholesky factor of the symmetric ``G``, or ``NumericalError`` if it is not safely PD."""
    if not np.all(np.isfinite(G)):
        raise NumericalError(f"{routine}: breakdown at k={k}: {name} is not finite; {hint}")
    w = np.linalg.eigvalsh(G)
    # Positive but below eps * size * largest means the solve returns noise, not a gain.
    if not w[0] > G.shape[0] * np.finfo(float).eps * max(abs(w[-1]), abs(w[0])):
        raise NumericalError(
            f"{routine}: breakdown at k={k}: {name} is singular or indefinite "
            f"(min eigenvalue {w[0]:.3g}, max {w[-1]:.3g}); {hint}"
        )
    return cho_factor(G, lower=True)


# A weight given per step without an (N, r, r) array: ``k -> (r, r)`` (the oracle's w_k I / n_x).
StepWeights = Callable[[int], np.ndarray]


def lqr_gains(
    A: np.ndarray, B: np.ndarray, Q: Union[np.ndarray, StepWeights], R: np.ndarray, Q_N: np.ndarray,
    M: np.ndarray | None = None, keep: bool = True, progress: Callable[[int], None] | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Time-varying LQR gains by the backward Riccati recursion (paper eqs. (r_1), (r_2)).

    Minimizes ``sum_{k<N} (da_k' Q_k da_k + du_k' R_k du_k + 2 da_k' M_k du_k) + da_N' Q_N da_N``
    with ``du_k = -L_k da_k``::

        S_N = Q_N
        L_k = (R_k + B_k' S_{k+1} B_k)^{-1} (B_k' S_{k+1} A_k + M_k'),     k = N-1 ... 0
        S_k = Q_k + A_k' S_{k+1} A_k - (A_k' S_{k+1} B_k + M_k) L_k

    (``M = 0``: ``S_k = Q_k + A_k' S_{k+1} (A_k - B_k L_k)``). The cross term ``M`` is the
    LQ standard form's ``S = C_1' D_12`` (scipy's ``solve_discrete_are(..., s=M)``); the stage
    weight ``[Q M; M' R]`` must be PSD.

    Parameters
    ----------
    A : ndarray, shape (N, r, r)
    B : ndarray, shape (N, r, n_u)
    Q : ndarray, shape (N, r, r) or (r, r), or a function ``k -> (r, r)``
        State weights for ``k < N`` (one matrix is used at every step; a function forms each
        when its step comes, so a full-order weight needs no ``(N, r, r)`` array).
    R : ndarray, shape (N, n_u, n_u) or (n_u, n_u)
        Control weights.
    Q_N : ndarray, shape (r, r)
        Terminal weight.
    M : ndarray, shape (N, r, n_u) or (r, n_u), optional
        Cross weights (None: none).
    keep : bool
        Return every ``S_k``; False: ``S`` is None and the recursion holds only ``S_{k+1}``
        (memory ``O(r^2)`` besides the gains; the gains are the same bits).
    progress : callable ``(steps_done)`` or None
        Called after each step of the recursion (``N`` in all).

    Returns
    -------
    L : ndarray, shape (N, n_u, r)
        Feedback gains.
    S : ndarray, shape (N+1, r, r), or None (``keep=False``)
        Cost-to-go matrices, symmetric PSD; ``S[N] = Q_N``.

    Raises
    ------
    ValueError
        Wrong shapes.
    NumericalError
        Non-finite input, ``R_k + B_k' S_{k+1} B_k`` not positive definite, or ``S_k``
        non-finite or indefinite.
    """
    A, B, N, r, n_u = check.system("lqr_gains", A, B)
    Q_at = Q if callable(Q) else check.per_step("lqr_gains", "Q", Q, N, (r, r)).__getitem__
    R = check.per_step("lqr_gains", "R", R, N, (n_u, n_u))
    Q_N = check.array("lqr_gains", "Q_N", Q_N, (r, r))
    for name, x in (("A", A), ("B", B), ("R", R)):
        check.finite(_LQR, name, x, per_step=True)
    if not callable(Q):
        check.finite(_LQR, "Q", np.asarray(Q, dtype=float).reshape((-1, r, r)), per_step=True)
    check.finite(_LQR, "Q_N", Q_N, per_step=False)
    if M is not None:
        M = check.per_step("lqr_gains", "M", M, N, (r, n_u))
        check.finite(_LQR, "M", M, per_step=True)

    L = np.zeros((N, n_u, r))
    S = np.zeros((N + 1, r, r)) if keep else None
    S_next = 0.5 * (Q_N + Q_N.T)
    if keep:
        S[N] = S_next
    _check_psd(_LQR, N, "S_N = Q_N", S_next, np.linalg.norm(S_next),
               "the terminal weight Q_N must be positive semi-definite")
    for k in range(N - 1, -1, -1):
        Q_k = check.array("lqr_gains", "Q[k]", Q_at(k), (r, r)) if callable(Q) else Q_at(k)
        if callable(Q):
            check.finite(_LQR, f"Q[k={k}]", Q_k, per_step=False)
        SB = S_next @ B[k]
        G = R[k] + B[k].T @ SB
        factor = _factor_pd(
            _LQR, k, "R + B'S B", 0.5 * (G + G.T),
            "R must be positive definite (increase it)",
        )
        if M is None:
            L[k] = cho_solve(factor, SB.T @ A[k])
            ASA = A[k].T @ S_next @ A[k]
            S_k = Q_k + ASA - (A[k].T @ SB) @ L[k]  # = Q_k + A_k' S_{k+1} (A_k - B_k L_k)
        else:
            L[k] = cho_solve(factor, SB.T @ A[k] + M[k].T)
            ASA = A[k].T @ S_next @ A[k]
            S_k = Q_k + ASA - (A[k].T @ SB + M[k]) @ L[k]
        S_next = 0.5 * (S_k + S_k.T)
        if keep:
            S[k] = S_next
        _check_psd(
            _LQR, k, "cost-to-go S", S_next, np.linalg.norm(Q_k) + np.linalg.norm(ASA),
            "the state weights Q must be positive semi-definite; "
            "otherwise the model is too ill-conditioned (for a ROM: lower its order)",
        )
        if progress is not None:
            progress(N - k)
    return L, S


def kalman_gains(
    A: np.ndarray,
    B: np.ndarray,
    C: np.ndarray,
    W: np.ndarray,
    V: np.ndarray,
    P_0: np.ndarray,
    keep: bool = True,
    progress: Callable[[int], None] | None = None,
    measure_first: bool = False,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Time-varying Kalman filter gains and covariances (paper eqs. (k_1)-(k_3), corrected).

    Measurements arrive at ``k = 1 .. N``; the initial state is known up to ``P_0``::

        P[0] = P_0,  K[0] = 0
        P_minus  = A_k P[k] A_k' + B_k W B_k'
        K[k+1]   = P_minus C_{k+1}' (C_{k+1} P_minus C_{k+1}' + V)^{-1}
        P[k+1]   = (I - K[k+1] C_{k+1}) P_minus

    ``P[k]`` is the filtered covariance ``Cov(da_k | dy_1 .. dy_k)``.

    Parameters
    ----------
    A : ndarray, shape (N, r, r)
    B : ndarray, shape (N, r, n_u)
        The channels the process noise enters by: the control channels (paper eq. (rom)), or a
        model's disturbance channels ``B_w`` (``(N, r, n_w)``, with ``W`` n_w-sized); only
        ``B_k W B_k'`` is used.
    C : ndarray, shape (N+1, n_y, r)
    W : ndarray, shape (n_u, n_u)
        Process noise covariance (of the channels of ``B``).
    V : ndarray, shape (n_y, n_y)
        Measurement noise covariance.
    P_0 : ndarray, shape (r, r)
        Initial covariance (0 when the initial state is known).
    keep : bool
        Return every ``P[k]``; False: ``P`` is None and the recursion holds only ``P[k]``
        (memory ``O(r^2)`` besides the gains; the gains are the same bits).
    progress : callable ``(steps_done)`` or None
        Called after each step of the recursion (``N`` in all).
    measure_first : bool
        ``y_0`` is measured too (before ``u_0``): ``K[0] = P_0 C_0' (C_0 P_0 C_0' + V)^{-1}``,
        ``P[0] = (I - K[0] C_0) P_0``, and ``da_hat_0 = K[0] dy_0`` (False: ``K[0] = 0``, ``P[0] = P_0``).

    Returns
    -------
    K : ndarray, shape (N+1, r, n_y)
        Filter gains; ``K[0] = 0`` unless ``measure_first``.
    P : ndarray, shape (N+1, r, r), or None (``keep=False``)
        Filtered covariances, symmetric PSD.

    Raises
    ------
    ValueError
        Wrong shapes.
    NumericalError
        Non-finite input, a singular innovation covariance ``C P_minus C' + V``, or ``P``
        non-finite or indefinite.
    """
    A, B, N, r, n_u = check.system("kalman_gains", A, B)
    C = check.array("kalman_gains", "C", C, (N + 1, None, r), ("N+1", "n_y", "r"))
    n_y = C.shape[1]
    W = check.array("kalman_gains", "W", W, (n_u, n_u))
    V = check.array("kalman_gains", "V", V, (n_y, n_y))
    P_0 = check.array("kalman_gains", "P_0", P_0, (r, r))
    for name, x in (("A", A), ("B", B), ("C", C)):
        check.finite(_KF, name, x, per_step=True)
    for name, x in (("W", W), ("V", V), ("P_0", P_0)):
        check.finite(_KF, name, x, per_step=False)
    W = 0.5 * (W + W.T)
    V = 0.5 * (V + V.T)

    K = np.zeros((N + 1, r, n_y))
    P = np.zeros((N + 1, r, r)) if keep else None
    P_k = 0.5 * (P_0 + P_0.T)
    if keep:
        P[0] = P_k
    _check_psd(_KF, 0, "P_0", P_k, np.linalg.norm(P_k),
               "the initial covariance P_0 must be positive semi-definite")
    if measure_first:   # y_0 seen before u_0: the update of the prior P_0
        CP = C[0] @ P_k
        S_y = CP @ C[0].T + V
        factor = _factor_pd(_KF, 0, "innovation covariance C P C' + V", 0.5 * (S_y + S_y.T),
                            "V must be positive definite")
        K[0] = cho_solve(factor, CP).T
        P_k = P_k - K[0] @ CP
        P_k = 0.5 * (P_k + P_k.T)
        if keep:
            P[0] = P_k
    for k in range(N):
        P_minus = A[k] @ P_k @ A[k].T + B[k] @ W @ B[k].T
        P_minus = 0.5 * (P_minus + P_minus.T)
        CP = C[k + 1] @ P_minus
        S_y = CP @ C[k + 1].T + V
        factor = _factor_pd(
            _KF, k + 1, "innovation covariance C P C' + V", 0.5 * (S_y + S_y.T),
            "V must be positive definite (the sensors may see no state "
            "at this step)",
        )
        # S_y is symmetric, so P_minus C' S_y^{-1} = (S_y^{-1} C P_minus)'.
        K[k + 1] = cho_solve(factor, CP).T
        P_next = P_minus - K[k + 1] @ CP
        P_k = 0.5 * (P_next + P_next.T)
        if keep:
            P[k + 1] = P_k
        _check_psd(
            _KF, k + 1, "covariance P", P_k, np.linalg.norm(P_minus),
            "W must be positive semi-definite; otherwise the model is too "
            "ill-conditioned (for a ROM: lower its order)",
        )
        if progress is not None:
            progress(k + 1)
    return K, P


def kalman_step(
    da_hat: np.ndarray,
    du: np.ndarray,
    dy_next: np.ndarray,
    A_k: np.ndarray,
    B_k: np.ndarray,
    C_next: np.ndarray,
    K_next: np.ndarray,
    return_innovation: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """One filter update for a batch of runs (paper eq. (k_1))::

        da_minus     = A_k da_hat_k + B_k du_k
        da_hat_{k+1} = da_minus + K[k+1] (dy_{k+1} - C_{k+1} da_minus)

    Parameters
    ----------
    da_hat : ndarray, shape (R, r)
        Estimates at time ``k``, one row per run.
    du : ndarray, shape (R, n_u)
        Control deviations applied at time ``k``.
    dy_next : ndarray, shape (R, n_y)
        Measured output deviations at time ``k+1``.
    A_k : ndarray, shape (r, r)
    B_k : ndarray, shape (r, n_u)
    C_next : ndarray, shape (n_y, r)
        ``C[k+1]``.
    K_next : ndarray, shape (r, n_y)
        ``K[k+1]`` from :func:`kalman_gains`.
    return_innovation : bool
        Also return the innovations ``dy_{k+1} - C_{k+1} da_minus`` (R, n_y) (a consistency test).

    Returns
    -------
    ndarray, shape (R, r)
        Estimates at time ``k+1`` (and the innovations, with ``return_innovation``).
    """
    da_hat = check.array("kalman_step", "da_hat", da_hat, (None, None), ("R", "r"))
    runs, r = da_hat.shape
    A_k = check.array("kalman_step", "A_k", A_k, (r, r))
    B_k = check.array("kalman_step", "B_k", B_k, (r, None), ("r", "n_u"))
    C_next = check.array("kalman_step", "C_next", C_next, (None, r), ("n_y", "r"))
    n_u, n_y = B_k.shape[1], C_next.shape[0]
    K_next = check.array("kalman_step", "K_next", K_next, (r, n_y))
    du = check.array("kalman_step", "du", du, (runs, n_u))
    dy_next = check.array("kalman_step", "dy_next", dy_next, (runs, n_y))
    da_minus = rows_times(da_hat, A_k) + rows_times(du, B_k)
    innov = dy_next - rows_times(da_minus, C_next)
    da_next = da_minus + rows_times(innov, K_next)
    return (da_next, innov) if return_innovation else da_next


class InitialMeasurement:
    """The ROM filter's take of ``y_0`` before ``u_0`` (``design.measure_initial``: a gain
    ``K[0] != 0``, docs/design.md "Kalman filter (eqs. (k_1)-(k_3))"), for a controller with ``K`` and ``da_hat``:
    the Monte Carlo calls :meth:`observe_initial` after ``reset`` and before ``control(0)``
    where :attr:`measures_initial` holds."""

    K: np.ndarray
    da_hat: np.ndarray

    @property
    def measures_initial(self) -> bool:
        """Whether the filter takes ``y_0`` (a gain ``K[0] != 0``)."""
        return bool(np.any(self.K[0]))

    def observe_initial(self, dy_0: np.ndarray) -> None:
        """``da_hat_0 = K[0] dy_0`` (``dy_0 (R, n_y)``)."""
        self.da_hat = rows_times(dy_0, self.K[0])
