"""The rate weight in the LQR design (numerics/control/rate.py) against a brute-force quadratic
over the whole remaining horizon and scipy's discrete algebraic Riccati equation."""

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from soc_cli.numerics.control.rate import augmented_cost_to_go, rate_lqr_gains


def _system(seed, N=9, r=3, n_u=2, cross=True):
    rng = np.random.default_rng(seed)
    A = np.empty((N, r, r))
    for k in range(N):
        X = rng.standard_normal((r, r))
        A[k] = 1.05 * X / np.abs(np.linalg.eigvals(X)).max()
    B = rng.standard_normal((N, r, n_u))
    # a PSD stage weight [Q M; M' R] from z = C1 a + D12 u plus a little of each block
    C1 = rng.standard_normal((N, 2, r))
    D12 = rng.standard_normal((N, 2, n_u))
    Q = np.einsum("kzi,kzj->kij", C1, C1) + 0.1 * np.eye(r)
    R = np.einsum("kzi,kzj->kij", D12, D12) + 0.2 * np.eye(n_u)
    M = np.einsum("kzi,kzj->kij", C1, D12) if cross else None
    Q_N = np.eye(r) * 0.7
    X = rng.standard_normal((n_u, n_u))
    R_d = X @ X.T + 0.5 * np.eye(n_u)
    return A, B, Q, R, Q_N, M, R_d


def _brute_force(A, B, Q, R, Q_N, M, R_d, m):
    """The cost from step m as a quadratic form in z = [U; a_m; p] (U = du_m .. du_{N-1},
    p = du_{m-1}) built by stacking the predictions: (G_UU, G_U_rest, G_rest_rest)."""
    N, r, n_u = B.shape
    H = N - m
    n = H * n_u + r + n_u
    a = np.zeros((r, n))                       # a_k = a @ z
    a[:, H * n_u:H * n_u + r] = np.eye(r)
    prev = np.zeros((n_u, n))                  # du_{k-1} = prev @ z
    prev[:, H * n_u + r:] = np.eye(n_u)
    G = np.zeros((n, n))
    for s, k in enumerate(range(m, N)):
        u = np.zeros((n_u, n))
        u[:, s * n_u:(s + 1) * n_u] = np.eye(n_u)
        G += a.T @ Q[k] @ a + u.T @ R[k] @ u
        if M is not None:
            G += a.T @ M[k] @ u + u.T @ M[k].T @ a
        if k >= 1:
            d = u - prev
            G += d.T @ R_d @ d
        a = A[k] @ a + B[k] @ u
        prev = u
    G += a.T @ Q_N @ a
    k = H * n_u
    return G[:k, :k], G[:k, k:], G[k:, k:]


@pytest.mark.parametrize("cross", [True, False])
@pytest.mark.parametrize("m", [0, 1, 4, 8])
def test_rate_gains_are_the_brute_force_optimum_over_the_rest_of_the_horizon(cross, m):
    A, B, Q, R, Q_N, M, R_d = _system(3, cross=cross)
    L, L_u, S, S_u = rate_lqr_gains(A, B, Q, R, Q_N, M, R_d)
    G_UU, G_Ur, G_rr = _brute_force(A, B, Q, R, Q_N, M, R_d, m)
    first = -np.linalg.solve(G_UU, G_Ur)[:B.shape[2]]       # du_m as a map of [a_m; du_{m-1}]
    np.testing.assert_allclose(np.hstack([-L[m], -L_u[m]]), first, rtol=0, atol=1e-10 * np.abs(first).max())
    if m == 0:
        assert np.all(L_u[0] == 0.0)          # no move before the first: the first pays no rate
    # the optimal cost-to-go from (a_m, du_{m-1}) is xi' S_aug xi
    value = G_rr - G_Ur.T @ np.linalg.solve(G_UU, G_Ur)
    np.testing.assert_allclose(augmented_cost_to_go(S, S_u)[m], value, rtol=0, atol=1e-10 * np.abs(value).max())


def test_long_horizon_rate_gains_are_the_augmented_dare_solution():
    """Time-invariant, 400 steps: mid-horizon, the gains on [a; du_{k-1}] are the stationary
    ones of the augmented system [A 0; 0 0], [B; I] from scipy's solve_discrete_are."""
    rng = np.random.default_rng(5)
    r, n_u, N = 4, 2, 400
    X = rng.standard_normal((r, r))
    A = 1.1 * X / np.abs(np.linalg.eigvals(X)).max()        # unstable: the gains matter
    B = rng.standard_normal((r, n_u))
    C1 = rng.standard_normal((3, r))
    D12 = rng.standard_normal((3, n_u))
    Q, R, M = C1.T @ C1 + 0.05 * np.eye(r), D12.T @ D12 + 0.1 * np.eye(n_u), C1.T @ D12
    R_d = np.diag([2.0, 0.5])
    L, L_u, S, S_u = rate_lqr_gains(np.broadcast_to(A, (N, r, r)), np.broadcast_to(B, (N, r, n_u)),
                                    Q, R, np.zeros((r, r)), M, R_d)
    Aa = np.block([[A, np.zeros((r, n_u))], [np.zeros((n_u, r + n_u))]])
    Ba = np.vstack([B, np.eye(n_u)])
    Qa = np.block([[Q, np.zeros((r, n_u))], [np.zeros((n_u, r)), R_d]])
    Ra = R + R_d
    Ma = np.vstack([M, -R_d])
    X = solve_discrete_are(Aa, Ba, Qa, Ra, s=Ma)
    K = np.linalg.solve(Ra + Ba.T @ X @ Ba, Ba.T @ X @ Aa + Ma.T)
    k = N // 2
    np.testing.assert_allclose(np.hstack([L[k], L_u[k]]), K, rtol=0, atol=1e-9 * np.abs(K).max())
    np.testing.assert_allclose(augmented_cost_to_go(S, S_u)[k], X, rtol=1e-9, atol=1e-9 * np.abs(X).max())
