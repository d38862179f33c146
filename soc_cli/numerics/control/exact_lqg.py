"""The exact finite-horizon LQG of a known linear system with shared process and sensor noise.

A yardstick for benchmark systems whose matrices are known (controlgym's COMPleib problems),
and the detection of degenerate tasks whose finite-horizon optimum lets unpenalized unstable
modes grow. Pure numpy/scipy on full matrices (for small n_x: the yardstick, not the default
path). The system, for k = 0 ... N-1:

    x_{k+1} = A x_k + B u_k + G w_k,      y_k = C x_k + H w_k + v_k,
    w_k ~ N(0, Sigma_w),   v_k ~ N(0, Sigma_v),   x_0 ~ N(m_0, Sigma_0),

all independent. The same w_k drives the state and the sensor (controlgym: G = B1, H = D21),
so process and sensor noise are correlated, ``E[G w (H w)'] = G Sigma_w H'``. The controller
sees y_0 ... y_k (and its own past inputs) before it chooses u_k. The cost is

    J = E[ sum_{k<N} x_k' Q x_k + u_k' R u_k + 2 x_k' S u_k  +  x_N' Q_N x_N ].

The optimum (exact, not the stationary approximation): a joint Kalman update of (x_k, w_k)
on y_k, then

    u_k = -L_k xhat_{k|k} - F_k what_{k|k},
    G_k = R + B' P_{k+1} B,   L_k = G_k^{-1} (B' P_{k+1} A + S'),   F_k = G_k^{-1} B' P_{k+1} G,
    P_N = Q_N,   P_k = Q + A' P_{k+1} A - (A' P_{k+1} B + S) L_k.

``F_k`` is the part the usual LQG lacks: y_k carries H w_k, hence news of the w_k that is about
to push x_{k+1}, and the input acts on it at once (zero when G Sigma_w H' = 0). By completing
the square in u_k (w_k is independent of x_k),

    J = m_0' P_0 m_0 + tr(P_0 Sigma_0) + sum_k tr((G' P_{k+1} G - F_k' G_k F_k) Sigma_w)
        + sum_k tr([L_k F_k]' G_k [L_k F_k] Pi_k),

with ``Pi_k`` the joint posterior covariance of (x_k, w_k) given y_0..y_k.
:func:`exact_lqg` also propagates the closed loop's second moments forward, which gives the
stage-only (H2) cost and the terminal term separately, and the same J by another route.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import cho_factor, cho_solve, solve_discrete_are

from soc_cli.errors import NumericalError

from .. import validation as check

__all__ = ["LQGSystem", "ExactLQG", "TerminalWeight", "LinearLoop", "LoopCost", "exact_lqg", "simulate_exact_lqg",
           "loop_cost", "measurement_floor", "stabilizing_terminal_weight", "MEASUREMENT_FLOOR_REL"]

# Sensor-noise floor relative to the largest eigenvalue of the output's one-step noise: 1e-6
# gives the perfectly measured directions an error standard deviation 1e-3 of that noise (a
# relative cost change of order 1e-6) while the innovation covariance keeps a condition number
# <= 1e6, so the gains' solves keep ~10 of 16 digits.
MEASUREMENT_FLOOR_REL = 1e-10


def measurement_floor(C: np.ndarray, G: np.ndarray, H: np.ndarray, Sigma_w: np.ndarray,
                      Sigma0: np.ndarray | None = None, rel: float = MEASUREMENT_FLOOR_REL) -> float:
    """The variance ``delta`` of an independent sensor noise ``delta I`` to add where H Sigma_w H' is singular.

    Parameters
    ----------
    C : (n_y, n_x)
    G : (n_x, n_w)
    H : (n_y, n_w)
    Sigma_w : (n_w, n_w)
    Sigma0 : (n_x, n_x), optional
        Initial covariance (part of the outputs' scale).
    rel : float
        Relative size (:data:`MEASUREMENT_FLOOR_REL`).

    Returns
    -------
    float
        0 when ``H Sigma_w H'`` is positive definite (the sensors are noisy already); otherwise
        ``rel`` times the largest eigenvalue of ``C (G Sigma_w G' + Sigma0) C' + H Sigma_w H'``,
        the outputs' fresh noise after one step plus their initial spread (1 if that is 0 too).
    """
    V = H @ Sigma_w @ H.T
    lam = np.linalg.eigvalsh(_sym(V))
    if lam.size and lam[0] > 1e-12 * max(lam[-1], 0.0):
        return 0.0
    X = G @ Sigma_w @ G.T + (0.0 if Sigma0 is None else np.asarray(Sigma0, dtype=float))
    Y = C @ X @ C.T + V
    top = float(np.linalg.eigvalsh(_sym(Y))[-1])
    return rel * (top if top > 1e-200 else 1.0)


@dataclass(frozen=True)
class TerminalWeight:
    """What :func:`stabilizing_terminal_weight` found.

    Attributes
    ----------
    Q_N : (n_x, n_x) ndarray
        The terminal weight to use: zeros when the task is not degenerate.
    R : (n_u, n_u) ndarray
        The control weight to design with: the task's, plus a floor on its null space when it is
        singular (the cost is still evaluated with the task's own R).
    degenerate : bool
    reason : str
        One line saying what was found and what was done.
    modes : (m,) complex ndarray
        The strictly unstable eigenvalues of A - B R^{-1} S' that Q - S R^{-1} S' does not see.
    """

    Q_N: np.ndarray
    R: np.ndarray
    degenerate: bool
    reason: str
    modes: np.ndarray


def _sym(M: np.ndarray) -> np.ndarray:
    return 0.5 * (M + M.T)


def _stabilizing_dare(A, B, Q, R, S):
    """The DARE's stabilizing solution, or None when scipy finds none (or it does not stabilize)."""
    try:
        X = solve_discrete_are(A, B, Q, R, s=S)
    except (np.linalg.LinAlgError, ValueError):
        return None
    if not np.all(np.isfinite(X)):
        return None
    X = _sym(X)
    K = np.linalg.solve(R + B.T @ X @ B, B.T @ X @ A + S.T)
    if max(abs(np.linalg.eigvals(A - B @ K))) >= 1.0:
        return None
    return X


# Relative size of the floors: on a singular R's null space (relative to the larger of R and
# B'QB, what one step of an input costs through the state) and on the state weight when the
# Riccati equation has no stabilizing solution.
_FLOOR_REL = 1e-6


def stabilizing_terminal_weight(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray,
                                S: np.ndarray | None = None, tol: float = 1e-8) -> TerminalWeight:
    """Detect a degenerate LQ task and give a terminal weight that keeps the loop bounded.

    With ``Abar = A - B R^{-1} S'`` and ``Qbar = Q - S R^{-1} S'`` the stage cost is
    ``x' Qbar x + v' R v`` in ``v = u + R^{-1} S' x``. A strictly unstable mode of ``Abar`` that
    ``Qbar`` does not see (the pair is not detectable, e.g. D12 square and invertible, so the
    input cancels z = C1 x + D12 u) costs nothing to leave alone: the finite-horizon optimum with
    terminal weight 0 lets it grow like |lambda|^k until it overflows. Then the terminal weight
    is the stabilizing solution of the Riccati equation (a fixed point of the recursion, so the
    gains are the stationary stabilizing ones throughout); if scipy finds none, that of the task
    with the state-weight floor ``Q + 1e-6 max(||Q||, 1) I``. A singular R (free input
    directions, where the recursion's last step is ill-posed) first gets the floor
    ``1e-6 max(||R||, ||B'QB||)`` on its null space.

    Parameters
    ----------
    A : (n_x, n_x)
    B : (n_x, n_u)
    Q : (n_x, n_x)
    R : (n_u, n_u)
    S : (n_x, n_u), optional
        Cross weight (zeros when None).
    tol : float
        A mode is unseen when ``||Qbar v|| <= tol * max(||Q||, ||S R^-1 S'||)`` for its unit
        eigenvector ``v``; strictly unstable means ``|lambda| > 1 + tol``.

    Returns
    -------
    TerminalWeight
    """
    A, B, Q, R = (np.asarray(M, dtype=float) for M in (A, B, Q, R))
    n_x, n_u = B.shape
    S = np.zeros((n_x, n_u)) if S is None else np.asarray(S, dtype=float)
    notes = []
    r, U = np.linalg.eigh(_sym(R))
    free = r <= 1e-12 * max(r[-1], 0.0)
    if free.any():
        eps = _FLOOR_REL * max(r[-1], np.linalg.norm(B.T @ Q @ B, 2), np.finfo(float).tiny)
        Nu = U[:, free]
        R = _sym(R + eps * Nu @ Nu.T)
        notes.append(f"R is singular ({int(free.sum())} free input direction(s)): floor {eps:.3g} on its null space")
    RiSt = np.linalg.solve(R, S.T)
    Abar = A - B @ RiSt
    SRS = S @ RiSt
    Qbar = _sym(Q - SRS)
    scale = max(np.linalg.norm(Q, 2), np.linalg.norm(SRS, 2), np.finfo(float).tiny)
    lam, V = np.linalg.eig(Abar)
    V = V / np.linalg.norm(V, axis=0)
    unseen = (np.abs(lam) > 1.0 + tol) & (np.linalg.norm(Qbar @ V, axis=0) <= tol * scale)
    modes = lam[unseen]
    if not modes.size:
        return TerminalWeight(np.zeros((n_x, n_x)), R, bool(notes), "; ".join(notes + ["detectable: terminal weight 0"]),
                              modes)
    notes.append(f"degenerate task: {modes.size} unstable mode(s) (|lambda| up to {np.abs(modes).max():.4g}) carry no "
                 "cost (Q - S R^-1 S' = 0 on them)")
    X = _stabilizing_dare(A, B, Q, R, S)
    if X is not None:
        notes.append("terminal weight = the stabilizing Riccati solution")
    else:
        eps = _FLOOR_REL * max(np.linalg.norm(Q, 2), 1.0)
        X = _stabilizing_dare(A, B, Q + eps * np.eye(n_x), R, S)
        if X is None:
            raise NumericalError("stabilizing_terminal_weight: no stabilizing Riccati solution even with a "
                                 "state-weight floor; is (A, B) stabilizable?")
        notes.append(f"no stabilizing Riccati solution: terminal weight from the state-weight floor Q + {eps:.3g} I")
    return TerminalWeight(X, R, True, "; ".join(notes), modes)


@dataclass(frozen=True)
class LQGSystem:
    """The known linear system, its quadratic cost and its noise (the module docstring), as one value.

    The arrays are checked once, here, against each other (float arrays; a float64 array is kept
    as it is). ``S`` None is zeros; ``m0`` may be given in any shape of ``n_x`` entries.

    Attributes
    ----------
    A : (n_x, n_x)
    B : (n_x, n_u)
    C : (n_y, n_x)
    Q : (n_x, n_x)
    R : (n_u, n_u)
    S : (n_x, n_u), or None for zeros
        Cross weight.
    G : (n_x, n_w)
        Disturbance channel into the state.
    H : (n_y, n_w)
        The same disturbance into the sensors.
    Sigma_w : (n_w, n_w)
    Sigma_v : (n_y, n_y)
        Independent sensor noise (a floor, :func:`measurement_floor`).
    m0 : (n_x,)
    Sigma0 : (n_x, n_x)
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    S: np.ndarray | None
    G: np.ndarray
    H: np.ndarray
    Sigma_w: np.ndarray
    Sigma_v: np.ndarray
    m0: np.ndarray
    Sigma0: np.ndarray

    def __post_init__(self) -> None:
        name = "LQGSystem"
        A = np.asarray(self.A, dtype=float)
        if A.ndim != 2 or A.shape[0] != A.shape[1]:
            raise ValueError(f"{name}: A must have shape (n_x, n_x), found {A.shape}")
        n_x = A.shape[0]
        B = check.array(name, "B", self.B, (n_x, None), ("n_x", "n_u"))
        n_u = B.shape[1]
        C = check.array(name, "C", self.C, (None, n_x), ("n_y", "n_x"))
        n_y = C.shape[0]
        G = check.array(name, "G", self.G, (n_x, None), ("n_x", "n_w"))
        n_w = G.shape[1]
        H = check.array(name, "H", self.H, (n_y, n_w), ("n_y", "n_w"))
        Q = check.array(name, "Q", self.Q, (n_x, n_x), ("n_x", "n_x"))
        R = check.array(name, "R", self.R, (n_u, n_u), ("n_u", "n_u"))
        S = np.zeros((n_x, n_u)) if self.S is None else check.array(name, "S", self.S, (n_x, n_u), ("n_x", "n_u"))
        Sigma_w = check.array(name, "Sigma_w", self.Sigma_w, (n_w, n_w), ("n_w", "n_w"))
        Sigma_v = check.array(name, "Sigma_v", self.Sigma_v, (n_y, n_y), ("n_y", "n_y"))
        m0 = np.asarray(self.m0, dtype=float)
        if m0.size != n_x:
            raise ValueError(f"{name}: m0 must have {n_x} entries (n_x), found shape {m0.shape}")
        Sigma0 = check.array(name, "Sigma0", self.Sigma0, (n_x, n_x), ("n_x", "n_x"))
        for key, value in dict(A=A, B=B, C=C, Q=Q, R=R, S=S, G=G, H=H, Sigma_w=Sigma_w, Sigma_v=Sigma_v,
                               m0=m0.reshape(n_x), Sigma0=Sigma0).items():
            object.__setattr__(self, key, value)

    @property
    def n_x(self) -> int:
        return self.B.shape[0]

    @property
    def n_u(self) -> int:
        return self.B.shape[1]

    @property
    def n_y(self) -> int:
        return self.H.shape[0]

    @property
    def n_w(self) -> int:
        return self.H.shape[1]


@dataclass(frozen=True)
class ExactLQG:
    """The exact finite-horizon LQG (module docstring) and its expected cost.

    Attributes
    ----------
    L : (N, n_u, n_x)
    F : (N, n_u, n_w)
    P : (N+1, n_x, n_x)
        Cost-to-go, ``P[N] = Q_N``.
    Kx : (N, n_x, n_y)
        ``xhat_{k|k} = xhat_{k|k-1} + Kx[k] e_k``, innovation ``e_k = y_k - C xhat_{k|k-1}``.
    Kw : (N, n_w, n_y)
        ``what_{k|k} = Kw[k] e_k``.
    Sigma : (N+1, n_x, n_x)
        Prior covariance of x_k given y_0..y_{k-1} (``Sigma[0] = Sigma_0``).
    Pi : (N, n_x + n_w, n_x + n_w)
        Joint posterior covariance of (x_k, w_k) given y_0..y_k.
    expected_cost : float
        J including the terminal term, by completing the square (backward).
    stage_cost, terminal_cost : float
        The sum of the expected stage costs and E[x_N' Q_N x_N], by propagating the closed loop's
        second moments forward (their sum equals ``expected_cost`` to round-off).
    stage_costs : (N,)
        Expected stage cost at each k.
    """

    L: np.ndarray
    F: np.ndarray
    P: np.ndarray
    Kx: np.ndarray
    Kw: np.ndarray
    Sigma: np.ndarray
    Pi: np.ndarray
    expected_cost: float
    stage_cost: float
    terminal_cost: float
    stage_costs: np.ndarray


def _chol(M: np.ndarray, what: str, k: int):
    try:
        return cho_factor(_sym(M), lower=True)
    except np.linalg.LinAlgError:
        raise NumericalError(f"exact_lqg: {what} is not positive definite at k = {k}; "
                             "a singular R needs a terminal weight (stabilizing_terminal_weight), "
                             "noise-free sensors a floor (measurement_floor)") from None


def exact_lqg(system: LQGSystem, N: int, Q_N=None, observe_first: bool = True) -> ExactLQG:
    """The exact time-varying LQG over N steps of the system in the module docstring.

    Parameters
    ----------
    system : LQGSystem
    N : int
    Q_N : (n_x, n_x), optional
        Terminal weight (zeros when None).
    observe_first : bool
        The controller sees ``y_0`` before ``u_0`` (the module docstring). False: the first
        measurement is ``y_1`` (soc's loop: its filter starts from the prior, ``K[0] = 0``, and
        ``y_k`` for ``k >= 1`` is seen before ``u_k``); ``Kx[0] = Kw[0] = 0``.

    Returns
    -------
    ExactLQG
    """
    A, B, C, Q, R, S, G, H = system.A, system.B, system.C, system.Q, system.R, system.S, system.G, system.H
    Sigma_w, Sigma_v, m0, Sigma0 = system.Sigma_w, system.Sigma_v, system.m0, system.Sigma0
    n_x, n_u, n_y, n_w = system.n_x, system.n_u, system.n_y, system.n_w
    Q_N = np.zeros((n_x, n_x)) if Q_N is None else np.asarray(Q_N, dtype=float)

    P = np.empty((N + 1, n_x, n_x))
    L = np.empty((N, n_u, n_x))
    F = np.empty((N, n_u, n_w))
    Gk = np.empty((N, n_u, n_u))
    P[N] = Q_N
    for k in range(N - 1, -1, -1):
        Pn = P[k + 1]
        PB = Pn @ B
        Gk[k] = _sym(R + B.T @ PB)
        c = _chol(Gk[k], "R + B' P_{k+1} B", k)
        L[k] = cho_solve(c, PB.T @ A + S.T)
        F[k] = cho_solve(c, PB.T @ G)
        P[k] = _sym(Q + A.T @ Pn @ A - (A.T @ PB + S) @ L[k])
        if not np.all(np.isfinite(P[k])):
            raise NumericalError(f"exact_lqg: the cost-to-go overflowed at k = {k}")

    Hb = np.hstack([C, H])  # y = [C H] (x, w) + v
    AG = np.hstack([A, G])
    Sigma = np.empty((N + 1, n_x, n_x))
    Pi = np.empty((N, n_x + n_w, n_x + n_w))
    Kx = np.empty((N, n_x, n_y))
    Kw = np.empty((N, n_w, n_y))
    Ecov = np.empty((N, n_y, n_y))  # innovation covariance
    Sigma[0] = Sigma0
    prior = np.zeros((n_x + n_w, n_x + n_w))
    prior[n_x:, n_x:] = Sigma_w
    for k in range(N):
        prior[:n_x, :n_x] = Sigma[k]
        PH = prior @ Hb.T
        Ecov[k] = _sym(Hb @ PH + Sigma_v)
        if k == 0 and not observe_first:   # no y_0: the posterior is the prior
            K = np.zeros((n_x + n_w, n_y))
        else:
            c = _chol(Ecov[k], "the innovation covariance C Sigma C' + H Sigma_w H' + Sigma_v", k)
            K = cho_solve(c, PH.T).T
        Kx[k], Kw[k] = K[:n_x], K[n_x:]
        Pi[k] = _sym(prior - K @ PH.T)
        Sigma[k + 1] = _sym(AG @ Pi[k] @ AG.T)

    LF = np.concatenate([L, F], axis=2)  # (N, n_u, n_x + n_w)
    J = float(m0 @ P[0] @ m0 + np.trace(P[0] @ Sigma0))
    for k in range(N):
        J += float(np.trace((G.T @ P[k + 1] @ G - F[k].T @ Gk[k] @ F[k]) @ Sigma_w))
        J += float(np.trace(LF[k].T @ Gk[k] @ LF[k] @ Pi[k]))

    # forward: M = E[xhat_{k|k-1} xhat_{k|k-1}'], xi = (xhat_{k|k}, what_{k|k}) = (xhat^- + Kx e, Kw e)
    M = np.outer(m0, m0)
    stage = np.empty(N)
    for k in range(N):
        K = np.vstack([Kx[k], Kw[k]])
        Xi = K @ Ecov[k] @ K.T
        Xi[:n_x, :n_x] += M
        U = -LF[k]
        Exx = Xi[:n_x, :n_x] + Pi[k][:n_x, :n_x]
        stage[k] = (np.sum(Q * Exx) + np.sum(R * (U @ Xi @ U.T)) + 2 * np.sum(S * (U @ Xi[:, :n_x]).T))
        T = AG + B @ U  # xhat_{k+1|k} = [A G] xi + B u = (AG - B LF) xi
        M = _sym(T @ Xi @ T.T)
    terminal = float(np.sum(Q_N * (M + Sigma[N])))
    return ExactLQG(L, F, P, Kx, Kw, Sigma, Pi, J, float(stage.sum()), terminal, stage)


def _factor(M: np.ndarray) -> np.ndarray:
    """A factor ``T`` with ``T T' = M`` for a PSD M (eigen-decomposition: M may be singular)."""
    lam, V = np.linalg.eigh(_sym(M))
    return V * np.sqrt(np.clip(lam, 0.0, None))


def simulate_exact_lqg(sol: ExactLQG, system: LQGSystem, runs: int, rng: np.random.Generator,
                       Q_N=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Monte Carlo of the closed loop of :func:`exact_lqg`, batched over runs.

    Parameters
    ----------
    sol : ExactLQG
    system : LQGSystem
        The true system and the noise drawn (its ``R`` is the one the cost is evaluated with).
    runs : int
    rng : numpy Generator
    Q_N : (n_x, n_x), optional

    Returns
    -------
    stage : (runs,)
        Sum over k < N of each run's stage cost (controlgym's H2 cost: minus its total reward).
    terminal : (runs,)
        ``x_N' Q_N x_N`` of each run (zeros without Q_N).
    x_N : (runs, n_x)
        The final states.
    """
    A, B, C, Q, R, S, G, H = system.A, system.B, system.C, system.Q, system.R, system.S, system.G, system.H
    N, n_u, n_x = sol.L.shape
    if (n_u, n_x) != (system.n_u, system.n_x):
        raise ValueError(f"simulate_exact_lqg: the solution's gains L are (N, {n_u}, {n_x}) (N, n_u, n_x), "
                         f"the system has n_u = {system.n_u}, n_x = {system.n_x}")
    n_y, n_w = system.n_y, system.n_w
    Tw, Tv, T0 = _factor(system.Sigma_w), _factor(system.Sigma_v), _factor(system.Sigma0)
    x = system.m0 + rng.standard_normal((runs, n_x)) @ T0.T
    xh = np.broadcast_to(system.m0, (runs, n_x)).copy()
    cost = np.zeros(runs)
    for k in range(N):
        w = rng.standard_normal((runs, n_w)) @ Tw.T
        v = rng.standard_normal((runs, n_y)) @ Tv.T
        e = x @ C.T + w @ H.T + v - xh @ C.T
        xf = xh + e @ sol.Kx[k].T
        wf = e @ sol.Kw[k].T
        u = -(xf @ sol.L[k].T + wf @ sol.F[k].T)
        cost += np.einsum("bi,ij,bj->b", x, Q, x) + np.einsum("bi,ij,bj->b", u, R, u) + 2 * np.einsum("bi,ij,bj->b", x, S, u)
        x = x @ A.T + u @ B.T + w @ G.T
        xh = xf @ A.T + u @ B.T + wf @ G.T
    terminal = np.zeros(runs) if Q_N is None else np.einsum("bi,ij,bj->b", x, np.asarray(Q_N, float), x)
    return cost, terminal, x


@dataclass(frozen=True)
class LinearLoop:
    """A linear output feedback of soc's form (the ROM-LQG, or the oracle on the full order).

    ``u_k = -L_k ahat_k``; the estimate starts at ``ahat^-_0 = 0`` and, with ``e_k = y_k - C_r,k
    ahat^-_k``, ``ahat_k = ahat^-_k + K_k e_k``, ``ahat^-_{k+1} = A_r,k ahat_k + B_r,k u_k``
    (soc's ``kalman_gains`` / ``LQGController``: ``K[0] = 0``, so ``y_0`` is not used). All in
    deviations from the nominal.

    Attributes
    ----------
    A_r : (N, r, r); B_r : (N, r, n_u); C_r : (N+1, n_y, r); L : (N, n_u, r); K : (N+1, r, n_y)
    """

    A_r: np.ndarray
    B_r: np.ndarray
    C_r: np.ndarray
    L: np.ndarray
    K: np.ndarray


@dataclass(frozen=True)
class LoopCost:
    """The exact expected cost of a :class:`LinearLoop` on a known system (:func:`loop_cost`).

    Attributes
    ----------
    stage_cost : float
        ``E sum_{k<N} x'Qx + u'Ru + 2x'Su`` (controlgym's H2 cost for its Q, R, S).
    stage_costs : (N,)
    terminal_cost : float
        ``E x_N' Q_N x_N`` (0 without Q_N).
    x_second_moment : (n_x, n_x)
        ``E x_N x_N'``.
    """

    stage_cost: float
    stage_costs: np.ndarray
    terminal_cost: float
    x_second_moment: np.ndarray


def loop_cost(system: LQGSystem, loop: LinearLoop, Q_N=None) -> LoopCost:
    """The exact expected cost of the loop on the system, by propagating second moments.

    The joint state ``s_k = (x_k, ahat^-_k)`` is linear in ``s_0``, the ``w_k`` and the ``v_k``,
    all Gaussian and independent (``y_k = C x_k + H w_k + v_k``: the sensors may share ``w_k``
    with the disturbance that pushes ``x_{k+1}``), so ``E s_k s_k'`` follows
    ``E s_{k+1} s_{k+1}' = Phi_k E s_k s_k' Phi_k' + Gamma_w Sigma_w Gamma_w' + Gamma_v Sigma_v
    Gamma_v'`` exactly, and each stage's expected cost is a trace against it (``s_0``: ``x_0 ~
    N(m0, Sigma0)`` in deviations, ``ahat^-_0 = 0``: with ``m0 != 0`` the loop's estimate starts
    off the mean). The yardstick of a Monte Carlo mean of the same loop: no sampling error.

    Parameters
    ----------
    system : LQGSystem
        The true system in deviations from the nominal (its ``R`` is the cost's).
    loop : LinearLoop
    Q_N : (n_x, n_x), optional

    Returns
    -------
    LoopCost
    """
    A, B, C, Q, R, S, G, H = system.A, system.B, system.C, system.Q, system.R, system.S, system.G, system.H
    n_x, n_u, n_w, n_y = system.n_x, system.n_u, system.n_w, system.n_y
    N, r = loop.A_r.shape[0], loop.A_r.shape[1]
    for name, M, shape in (("B_r", loop.B_r, (N, r, n_u)), ("C_r", loop.C_r, (N + 1, n_y, r)),
                           ("L", loop.L, (N, n_u, r)), ("K", loop.K, (N + 1, r, n_y))):
        if np.shape(M) != shape:
            raise ValueError(f"loop_cost: {name} must have shape {shape}, found {np.shape(M)}")
    n_s = n_x + r
    Ms = np.zeros((n_s, n_s))
    Ms[:n_x, :n_x] = system.Sigma0 + np.outer(system.m0, system.m0)
    stage = np.empty(N)
    for k in range(N):
        K, L = loop.K[k], loop.L[k]
        P = np.hstack([K @ C, np.eye(r) - K @ loop.C_r[k]])     # ahat_k = P s_k + K H w_k + K v_k
        Us, Uw, Uv = -L @ P, -L @ K @ H, -L @ K
        Xs = np.hstack([np.eye(n_x), np.zeros((n_x, r))])
        stage[k] = (np.sum(Q * (Xs @ Ms @ Xs.T)) + np.sum(R * (Us @ Ms @ Us.T)) + 2 * np.sum(S * (Xs @ Ms @ Us.T))
                    + np.sum(R * (Uw @ system.Sigma_w @ Uw.T)) + np.sum(R * (Uv @ system.Sigma_v @ Uv.T)))
        AL = loop.A_r[k] - loop.B_r[k] @ L
        Phi = np.vstack([A @ Xs + B @ Us, AL @ P])
        Gw = np.vstack([G + B @ Uw, AL @ K @ H])
        Gv = np.vstack([B @ Uv, AL @ K])
        Ms = _sym(Phi @ Ms @ Phi.T + Gw @ system.Sigma_w @ Gw.T + Gv @ system.Sigma_v @ Gv.T)
        if not np.all(np.isfinite(Ms)):
            raise NumericalError(f"loop_cost: the closed loop's second moments overflowed at k = {k + 1}")
    Mx = Ms[:n_x, :n_x]
    terminal = 0.0 if Q_N is None else float(np.sum(np.asarray(Q_N, float) * Mx))
    return LoopCost(float(stage.sum()), stage, terminal, Mx)
