"""mpc on the whole task: the cross term of performance outputs with a direct term, and the
rate weight through the move applied last — against stacked quadratics, the design's gains and
scipy's bounded least squares over the whole remaining horizon."""

import numpy as np
import pytest
from scipy.linalg import block_diag, cholesky, solve_triangular
from scipy.optimize import lsq_linear

from soc_cli.numerics.control.lqg import kalman_gains, lqr_gains
from soc_cli.numerics.control.mpc import MPCController, condense
from soc_cli.numerics.control.rate import rate_lqr_gains
from soc_cli.numerics.linear import ROM, Gains


def _task(seed, N=10, r=4, n_u=2, n_y=2, rate=False):
    """A random time-varying ROM and a task on z = C1 da + D12 du (Q, per-step R, cross M),
    optionally with a rate weight; the design's gains on it."""
    rng = np.random.default_rng(seed)
    A = np.empty((N, r, r))
    for k in range(N):
        X = rng.standard_normal((r, r))
        A[k] = 1.02 * X / np.abs(np.linalg.eigvals(X)).max()
    B = rng.standard_normal((N, r, n_u))
    C = rng.standard_normal((N + 1, n_y, r))
    C1 = rng.standard_normal((N + 1, 3, r))
    D12 = rng.standard_normal((N, 3, n_u))
    Q = np.einsum("kzi,kzj->kij", C1, C1) + 0.05 * np.eye(r)
    R = np.einsum("kzi,kzj->kij", D12, D12) + 0.1 * np.eye(n_u)
    M = np.einsum("kzi,kzj->kij", C1[:N], D12)
    R_d = np.diag([1.5, 0.4]) if rate else None
    if rate:
        L, L_u, S, S_u = rate_lqr_gains(A, B, Q[:N], R, Q[N], M, R_d)
    else:
        (L, S), L_u, S_u = lqr_gains(A, B, Q[:N], R, Q[N], M), None, None
    K, _ = kalman_gains(A, B, C, 0.5 * np.eye(n_u), 0.1 * np.eye(n_y), np.eye(r))
    rom = ROM(A=A, B=B, C=C)
    gains = Gains(L=L, K=K, S=S, Q=Q, R=R, M=M, L_u=L_u, S_u=S_u, R_d=R_d)
    return rom, gains, R_d


def _stacked_cost(rom, gains, R_d, k, end, terminal):
    """The cost from step k to ``end`` (``terminal`` the weight there) as a quadratic form in
    z = [U; da_k; du_{k-1}], built by stacking predictions: (G_UU, G_U_rest)."""
    A, B = rom.A, rom.B
    r, n_u = A.shape[1], B.shape[2]
    H = end - k
    n = H * n_u + r + n_u
    a = np.zeros((r, n))
    a[:, H * n_u:H * n_u + r] = np.eye(r)
    prev = np.zeros((n_u, n))
    prev[:, H * n_u + r:] = np.eye(n_u)
    G = np.zeros((n, n))
    for s, t in enumerate(range(k, end)):
        u = np.zeros((n_u, n))
        u[:, s * n_u:(s + 1) * n_u] = np.eye(n_u)
        G += a.T @ gains.Q[t] @ a + u.T @ gains.R[t] @ u + a.T @ gains.M[t] @ u + u.T @ gains.M[t].T @ a
        if R_d is not None and t >= 1:
            G += (u - prev).T @ R_d @ (u - prev)
        a = A[t] @ a + B[t] @ u
        prev = u
    G += a.T @ terminal @ a
    m = H * n_u
    return G[:m, :m], G[:m, m:]


def test_condense_with_a_cross_term_equals_the_stacked_quadratic():
    rom, gains, _ = _task(2)
    k, end = 2, 8
    A, B, Q, R, M, S = rom.A, rom.B, gains.Q, gains.R, gains.M, gains.S
    Hess, F = condense(A[k:end], B[k:end], Q[k:end], R[k:end], S[end], M[k:end])
    G_UU, G_Ur = _stacked_cost(rom, gains, None, k, end, S[end])
    r = A.shape[1]
    np.testing.assert_allclose(Hess, G_UU, rtol=0, atol=1e-12 * np.abs(G_UU).max())
    np.testing.assert_allclose(F, G_Ur[:, :r], rtol=0, atol=1e-12 * np.abs(G_Ur).max())
    # batched over a stack of horizons: the same bits as one at a time
    Hb, Fb = condense(*([X[s:s + 3] for s in range(4)] for X in (A, B, Q, R)), S[4:7],
                      [M[s:s + 3] for s in range(4)])
    for i in range(3):
        H1, F1 = condense(A[i:i + 4], B[i:i + 4], Q[i:i + 4], R[i:i + 4], S[i + 4], M[i:i + 4])
        np.testing.assert_allclose(Hb[i], H1, rtol=1e-14, atol=1e-14 * np.abs(H1).max())
        np.testing.assert_allclose(Fb[i], F1, rtol=1e-14, atol=1e-14 * np.abs(F1).max())


@pytest.mark.parametrize("rate", [False, True])
@pytest.mark.parametrize("horizon", [3, 100])
def test_unconstrained_mpc_is_the_designs_move(rate, horizon):
    """No bound: the first move is the design's, -L_k da_hat (- L_u,k du_{k-1} with the rate
    weight), at every step, the horizon the rest of the run (100) or shorter (3)."""
    rom, gains, R_d = _task(4, rate=rate)
    N, r, n_u = rom.N, rom.r, rom.n_u
    ctrl = MPCController(rom, gains, gains.R, (np.full(n_u, -np.inf), np.full(n_u, np.inf)), horizon, 50, 1e-10)
    ctrl.reset(30)
    rng = np.random.default_rng(5)
    for k in range(N):
        ctrl.da_hat = rng.standard_normal((30, r))
        ctrl.du_last = rng.standard_normal((30, n_u))
        du = ctrl.control(k)
        want = -ctrl.da_hat @ gains.L[k].T
        if rate:
            want = want - ctrl.du_last @ gains.L_u[k].T
        np.testing.assert_allclose(du, want, rtol=0, atol=1e-9 * np.abs(want).max())


@pytest.mark.parametrize("rate", [False, True])
def test_mpc_over_the_rest_of_the_run_is_the_bounded_optimum(rate):
    """Bounds that bind, the horizon the rest of the run from k = 3: every run's plan is the
    minimizer of the stacked task (cross term, rate) over the box, by scipy's BVLS."""
    rom, gains, R_d = _task(6, rate=rate)
    N, r, n_u = rom.N, rom.r, rom.n_u
    rng = np.random.default_rng(7)
    lower, upper = -rng.uniform(0.1, 0.5, (N, n_u)), rng.uniform(0.1, 0.5, (N, n_u))
    ctrl = MPCController(rom, gains, gains.R, (lower, upper), N, 500, 1e-12)
    runs, k = 12, 3
    ctrl.reset(runs)
    ctrl.da_hat = 2.0 * rng.standard_normal((runs, r))
    ctrl.du_last = rng.uniform(-0.3, 0.3, (runs, n_u))
    du = ctrl.control(k)
    G_UU, G_Ur = _stacked_cost(rom, gains, R_d, k, N, gains.Q[N])
    Mc = cholesky(G_UU)
    for i in range(runs):
        g = G_Ur @ np.concatenate([ctrl.da_hat[i], ctrl.du_last[i]])
        b = -solve_triangular(Mc, g, trans="T")
        res = lsq_linear(Mc, b, bounds=(lower[k:].ravel(), upper[k:].ravel()), method="bvls", tol=1e-15,
                         max_iter=5000)
        assert res.status > 0
        scale = np.abs(res.x).max()
        np.testing.assert_allclose(ctrl.last.x[i], res.x, rtol=0, atol=1e-7 * scale)
        np.testing.assert_allclose(du[i], res.x[:n_u], rtol=0, atol=1e-7 * scale)
    assert ctrl.last.constrained.mean() > 0.5


def test_mpc_feeds_back_the_applied_move():
    """update() keeps the deviation it is told (the applied one) for the next step's rate term."""
    rom, gains, R_d = _task(8, rate=True)
    n_u = rom.n_u
    ctrl = MPCController(rom, gains, gains.R, (np.full(n_u, -np.inf), np.full(n_u, np.inf)), 4, 50, 1e-10)
    ctrl.reset(3)
    applied = np.array([[0.1, -0.2], [0.0, 0.3], [1.0, 1.0]])
    ctrl.update(0, applied, np.zeros((3, rom.n_y)))
    np.testing.assert_array_equal(ctrl.du_last, applied)
    want = -ctrl.da_hat @ gains.L[1].T - applied @ gains.L_u[1].T
    np.testing.assert_allclose(ctrl.control(1), want, rtol=0, atol=1e-10 * np.abs(want).max())


@pytest.mark.parametrize("rate", [False, True])
def test_rate_limited_mpc_is_the_optimum_under_the_limit(rate):
    """A rate limit that binds, the horizon the rest of the run from k = 3: every run's plan is
    the minimizer of the stacked task over |u_i - u_{i-1}| <= limit (the move before the horizon
    the one applied last), by scipy's BVLS on the stacked problem in the moves' changes; the
    plan keeps the limit."""
    from soc_cli.numerics.control.mpc import RateLimitMPC

    rom, gains, R_d = _task(6, rate=rate)
    N, r, n_u = rom.N, rom.r, rom.n_u
    rng = np.random.default_rng(9)
    u_nom = rng.uniform(-0.2, 0.2, (N, n_u))
    dn = np.diff(u_nom, axis=0, prepend=u_nom[:1])
    limit = np.array([0.15, np.inf])
    ctrl = RateLimitMPC(rom, gains, gains.R, N, 500, 1e-12, limit, dn)
    runs, k = 12, 3
    ctrl.reset(runs)
    ctrl.da_hat = 2.0 * rng.standard_normal((runs, r))
    ctrl.du_last = rng.uniform(-0.1, 0.1, (runs, n_u))
    du = ctrl.control(k)
    H = N - k
    G_UU, G_Ur = _stacked_cost(rom, gains, R_d, k, N, gains.Q[N])
    # U = T v + E p, v_s = du_{k+s} - du_{k+s-1}
    T = np.kron(np.tril(np.ones((H, H))), np.eye(n_u))
    E = np.kron(np.ones((H, 1)), np.eye(n_u))
    Hv = T.T @ G_UU @ T
    Mc = cholesky(Hv)
    lim = np.tile(limit, H)
    lo, hi = -lim - dn[k:].ravel(), lim - dn[k:].ravel()
    for i in range(runs):
        p = ctrl.du_last[i]
        g = T.T @ (G_Ur @ np.concatenate([ctrl.da_hat[i], p]) + G_UU @ E @ p)
        res = lsq_linear(Mc, -solve_triangular(Mc, g, trans="T"), bounds=(lo, hi), method="bvls", tol=1e-15,
                         max_iter=5000)
        assert res.status > 0
        U = T @ res.x + E @ p
        scale = np.abs(U).max()
        np.testing.assert_allclose(ctrl.plan[i], U, rtol=0, atol=1e-7 * scale)
        np.testing.assert_allclose(du[i], U[:n_u], rtol=0, atol=1e-7 * scale)
        moves = np.diff(np.concatenate([p, ctrl.plan[i]]).reshape(-1, n_u), axis=0) + dn[k:]
        assert np.all(np.abs(moves[:, 0]) <= limit[0] * (1 + 1e-12))
    assert ctrl.last.constrained.mean() > 0.5


def test_a_rate_limit_that_never_binds_leaves_the_designs_move():
    from soc_cli.numerics.control.mpc import RateLimitMPC

    rom, gains, R_d = _task(4, rate=True)
    N, r, n_u = rom.N, rom.r, rom.n_u
    ctrl = RateLimitMPC(rom, gains, gains.R, 4, 50, 1e-10, np.full(n_u, 1e6), np.zeros((N, n_u)))
    ctrl.reset(20)
    rng = np.random.default_rng(3)
    for k in range(N):
        ctrl.da_hat = rng.standard_normal((20, r))
        ctrl.du_last = rng.standard_normal((20, n_u))
        want = -ctrl.da_hat @ gains.L[k].T - ctrl.du_last @ gains.L_u[k].T
        np.testing.assert_allclose(ctrl.control(k), want, rtol=0, atol=1e-9 * np.abs(want).max())
