"""The general task (issue 19): TaskCost's terms against hand formulas, the LQR's cross term
against scipy, the output-bounded MPC against SLSQP, the performance outputs' direct term."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are
from scipy.optimize import minimize

from soc_cli.numerics.control.lqg import kalman_gains, lqr_gains
from soc_cli.numerics.control.mpc import OutputBounds, OutputMPC
from soc_cli.numerics.control.weights import performance_weights, pod_state_weight
from soc_cli.numerics.cost import PerformanceTask, TaskCost
from soc_cli.numerics.identification.markov import direct_term
from soc_cli.numerics.linear import ROM, Gains
from tests.plugins.performance import PerformanceChain

rng = np.random.default_rng(7)


def _cost(**extra):
    return TaskCost.build(target=np.full(4, 2.0), N=6, dt=0.5, hold_start=1.0, transient_weight=0.1,
                          hold_weight=1.0, control_weight=0.3, covariance_weight=0.0, band=0.5,
                          u_lower=None, u_upper=None, **extra)


def test_default_task_keeps_the_scalar_formulas_bit_for_bit():
    c = _cost()
    x = rng.standard_normal((7, 4))
    u = rng.standard_normal((7, 2))
    assert c.state_weight is None and c.simple
    assert np.array_equal(c.state_term(3, x), c.weights[3] * np.mean((x - 2.0) ** 2, axis=-1))
    assert np.array_equal(c.control_term(u), 0.3 * np.sum(u * u, axis=-1))


def test_state_weight_vector_control_matrix_reference_rate_and_performance_terms():
    q = np.array([0.0, 1.0, 2.0, 5.0])
    R = np.array([[2.0, 0.5], [0.5, 1.0]])
    ref = np.array([0.2, -0.1])
    Rd = np.array([[1.0, 0.0], [0.0, 4.0]])
    W = np.array([[1.0, 0.2], [0.2, 2.0]])
    r = np.arange(12.0).reshape(6, 2)
    c = TaskCost.build(target=np.full(4, 2.0), N=6, dt=0.5, hold_start=1.0, transient_weight=0.1, hold_weight=1.0,
                       control_weight=R, covariance_weight=0.0, band=0.5, u_lower=None, u_upper=None,
                       state_weight=q, control_reference=ref, rate_weight=Rd, performance=PerformanceTask(W, r))
    x = rng.standard_normal((3, 4))
    u, up = rng.standard_normal((3, 2)), rng.standard_normal((3, 2))
    z = rng.standard_normal((3, 2))
    w = np.where(np.arange(7) * 0.5 >= 1.0, 1.0, 0.1)
    for b in range(3):
        d = x[b] - 2.0
        assert c.state_term(4, x)[b] == pytest.approx(w[4] * np.sum(q * d * d) / 4)
        e = u[b] - ref
        assert c.control_term(u)[b] == pytest.approx(e @ R @ e)
        f = u[b] - up[b]
        assert c.rate_term(u, up)[b] == pytest.approx(f @ Rd @ f)
        g = z[b] - r[2]
        assert c.performance_term(2, z)[b] == pytest.approx(w[2] * g @ W @ g)
    # the band covers the weighted states only (q_0 = 0 may leave it)
    inside = np.full((1, 4), 2.0)
    inside[0, 0] = 9.0
    assert c.state_in_band(inside)[0]
    inside[0, 1] = 9.0
    assert not c.state_in_band(inside)[0]


def test_scalar_state_weight_scales_the_state_term_and_keeps_the_schedule():
    c = _cost(state_weight=3.0)
    x = rng.standard_normal((2, 4))
    assert c.state_weight is None
    np.testing.assert_allclose(c.state_term(5, x), 3.0 * c.w[5] * np.mean((x - 2.0) ** 2, axis=-1))
    assert c.w[5] == 1.0 and c.weights[5] == 3.0


def test_lqr_cross_term_matches_scipy_dare_on_a_long_horizon():
    r, n_u, N = 4, 2, 400
    A = rng.standard_normal((r, r)) * 0.5
    B = rng.standard_normal((r, n_u))
    C1 = rng.standard_normal((3, r))
    D12 = rng.standard_normal((3, n_u))
    Q, R, M = C1.T @ C1, D12.T @ D12 + 0.1 * np.eye(n_u), C1.T @ D12
    P = solve_discrete_are(A, B, Q, R, s=M)
    L_inf = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A + M.T)
    L, S = lqr_gains(np.broadcast_to(A, (N, r, r)), np.broadcast_to(B, (N, r, n_u)), Q, R, P, M)
    np.testing.assert_allclose(L[0], L_inf, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(S[0], P, rtol=1e-9, atol=1e-9)
    # from a zero terminal weight the recursion converges to the same stabilizing solution
    L0, S0 = lqr_gains(np.broadcast_to(A, (N, r, r)), np.broadcast_to(B, (N, r, n_u)), Q, R, np.zeros((r, r)), M)
    np.testing.assert_allclose(S0[0], P, rtol=1e-7, atol=1e-8)


def test_performance_weights_are_the_lq_standard_form():
    N, r, n_u, n_z = 3, 2, 2, 3
    C_z = rng.standard_normal((N + 1, n_z, r))
    D_z = rng.standard_normal((N, n_z, n_u))
    W = np.diag([1.0, 2.0, 0.5])
    s = np.array([0.5, 1.0, 2.0, 9.0])
    Q0 = np.zeros((N + 1, r, r))
    Q, R, M = performance_weights(Q0, 0.1 * np.eye(n_u), C_z, D_z, W, s)
    for k in range(N):   # da' Q da + du' R du + 2 da' M du = s_k z' W z + 0.1 |du|^2
        da, du = rng.standard_normal(r), rng.standard_normal(n_u)
        z = C_z[k] @ da + D_z[k] @ du
        assert da @ Q[k] @ da + du @ R[k] @ du + 2 * da @ M[k] @ du == pytest.approx(s[k] * z @ W @ z + 0.1 * du @ du)
    assert not np.any(Q[N])


def test_pod_state_weight_is_the_projected_diagonal():
    U, _ = np.linalg.qr(rng.standard_normal((6, 3)))
    q = rng.uniform(0, 2, 6)
    np.testing.assert_allclose(pod_state_weight(U, q), U.T @ np.diag(q) @ U)
    assert pod_state_weight(U, None) is None


def test_direct_term_recovers_d12_exactly_for_a_linear_performance():
    from soc_cli.models import CheckedModel

    m = CheckedModel(PerformanceChain(), "chain")
    x = rng.standard_normal((5, m.n_x))
    u = rng.standard_normal((5, m.n_u))
    for central in (False, True):
        D = direct_term(m, x, u, 0.01, central=central, max_rollouts=7)
        np.testing.assert_allclose(D, np.broadcast_to(m.inner.D12, D.shape), atol=1e-12)


def test_output_mpc_first_move_matches_slsqp_on_the_hard_constrained_problem():
    N, r, n_u, H = 12, 3, 2, 5
    A = np.broadcast_to(np.array([[0.9, 0.2, 0], [0, 0.8, 0.1], [0, 0, 0.95]]), (N, r, r)).copy()
    B = np.broadcast_to(rng.standard_normal((r, n_u)), (N, r, n_u)).copy()
    C = np.broadcast_to(np.eye(r)[:2], (N + 1, 2, r)).copy()
    Q = np.broadcast_to(np.eye(r), (N + 1, r, r)).copy()
    R = 0.1 * np.eye(n_u)
    L, S = lqr_gains(A, B, Q[:-1], R, Q[-1])
    K, P = kalman_gains(A, B, C, np.eye(n_u), np.eye(2), np.zeros((r, r)))
    rom = ROM(A=A, B=B, C=C, C_z=C.copy())
    bounds = OutputBounds(C_z=rom.C_z, D_z=None, z_nominal=np.zeros((N, 2)), lower=np.array([-0.3, -np.inf]),
                          upper=None, active=np.ones(N, bool), penalty=1e6)
    mpc = OutputMPC(rom, Gains(L=L, K=K, S=S, P=P, Q=Q), R, (np.full((N, n_u), -2.0), np.full((N, n_u), 2.0)),
                    H, 200, 1e-10, bounds)
    mpc.reset(50)
    da = rng.standard_normal((50, r))
    mpc.da_hat = da.copy()
    k = 2
    du = mpc.control(k)

    def J(U, x0):
        U, x, c = U.reshape(H, n_u), x0.copy(), 0.0
        for s in range(H):
            c += (x @ Q[k + s] @ x if s else 0.0) + U[s] @ R @ U[s]
            x = A[k + s] @ x + B[k + s] @ U[s]
        return c + x @ S[k + H] @ x

    def cons(U, x0):
        U, x, out = U.reshape(H, n_u), x0.copy(), []
        for s in range(H):
            if s:
                out.append(x[0] + 0.3)
            x = A[k + s] @ x + B[k + s] @ U[s]
        return np.array(out)

    for i in range(8):
        res = minimize(J, np.zeros(H * n_u), args=(da[i],), method="SLSQP", bounds=[(-2, 2)] * (H * n_u),
                       constraints=[{"type": "ineq", "fun": cons, "args": (da[i],)}],
                       options={"ftol": 1e-14, "maxiter": 500})
        np.testing.assert_allclose(du[i], res.x[:n_u], atol=1e-5)


def test_output_mpc_is_feasible_where_the_bound_cannot_hold():
    """An impossible bound: the QP still solves (the exact penalty's dual box is never empty)."""
    N, r, n_u = 6, 2, 1
    A = np.broadcast_to(np.eye(r) * 0.9, (N, r, r)).copy()
    B = np.broadcast_to(np.array([[1.0], [0.0]]), (N, r, n_u)).copy()
    C = np.broadcast_to(np.eye(r), (N + 1, r, r)).copy()
    Q = np.broadcast_to(np.eye(r), (N + 1, r, r)).copy()
    L, S = lqr_gains(A, B, Q[:-1], np.eye(1), Q[-1])
    K, P = kalman_gains(A, B, C, np.eye(1), np.eye(2), np.zeros((r, r)))
    rom = ROM(A=A, B=B, C=C, C_z=C.copy())
    # state 2 is not controllable; ask it above 5 with moves within +-1
    bounds = OutputBounds(C_z=rom.C_z, D_z=None, z_nominal=np.zeros((N, 2)), lower=np.array([-np.inf, 5.0]),
                          upper=None, active=np.ones(N, bool), penalty=1e3)
    mpc = OutputMPC(rom, Gains(L=L, K=K, S=S, P=P, Q=Q), np.eye(1), (np.full((N, 1), -1.0), np.full((N, 1), 1.0)),
                    3, 200, 1e-9, bounds)
    mpc.reset(50)
    du = mpc.control(0)
    assert np.all(np.isfinite(du)) and np.all(np.abs(du) <= 1.0)
