"""``kalman_gains(..., measure_first=True)``: the filter that also takes y_0 is exact Gaussian
conditioning on y_0 .. y_k (the stacked Gaussian of x_0, the w's and v_0 .. v_N, conditioned
directly: an independent computation); without it K[0] = 0 and P[0] = P_0 as before."""

import numpy as np
from scipy.linalg import block_diag

from soc_cli.numerics.control.lqg import kalman_gains


def _system(seed=5, N=6, r=3, n_u=2, n_y=2):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((N, r, r)) * 0.7
    B = rng.standard_normal((N, r, n_u))
    C = rng.standard_normal((N + 1, n_y, r))
    W = np.array([[0.5, 0.1], [0.1, 0.3]])
    V = np.array([[0.2, 0.05], [0.05, 0.4]])
    P_0 = np.array([[2.0, 0.3, 0.0], [0.3, 1.0, 0.2], [0.0, 0.2, 0.5]])
    return A, B, C, W, V, P_0


def _maps(A, B, C, W, V, P_0):
    """x_k = Mx[k] z, y_k = My[k] z for z = (x_0, w_0..w_{N-1}, v_0..v_N), and Cov(z)."""
    N, r, n_u = B.shape
    n_y = C.shape[1]
    n_z = r + N * n_u + (N + 1) * n_y
    Mx = np.zeros((N + 1, r, n_z))
    Mx[0, :, :r] = np.eye(r)
    My = np.zeros((N + 1, n_y, n_z))
    off = r + N * n_u
    for k in range(N + 1):
        if k:
            Mx[k] = A[k - 1] @ Mx[k - 1]
            Mx[k, :, r + (k - 1) * n_u: r + k * n_u] += B[k - 1]
        My[k] = C[k] @ Mx[k]
        My[k, :, off + k * n_y: off + (k + 1) * n_y] = np.eye(n_y)
    return Mx, My, block_diag(P_0, *[W] * N, *[V] * (N + 1))


def test_measuring_y0_is_exact_conditioning_from_k_0():
    A, B, C, W, V, P_0 = _system()
    N, r = A.shape[0], A.shape[1]
    K, P = kalman_gains(A, B, C, W, V, P_0, measure_first=True)
    Mx, My, S = _maps(A, B, C, W, V, P_0)
    for k in range(N + 1):
        Y = My[: k + 1].reshape(-1, S.shape[0])
        Y_past = My[:k].reshape(-1, S.shape[0])
        gain = np.linalg.solve(Y @ S @ Y.T, Y @ S @ Mx[k].T).T
        P_true = Mx[k] @ S @ Mx[k].T - gain @ Y @ S @ Mx[k].T
        np.testing.assert_allclose(P[k], P_true, rtol=0, atol=1e-10 * np.abs(P_true).max())
        # K[k]: the regression of x_k on the innovation of y_k given y_0 .. y_{k-1}
        M = np.vstack([Mx[k], My[k]])
        if k:
            g = np.linalg.solve(Y_past @ S @ Y_past.T, Y_past @ S @ M.T).T
            J = M @ S @ M.T - g @ Y_past @ S @ M.T
        else:
            J = M @ S @ M.T
        K_true = np.linalg.solve(J[r:, r:], J[r:, :r]).T
        np.testing.assert_allclose(K[k], K_true, rtol=0, atol=1e-10 * np.abs(K_true).max())
    assert np.any(K[0])


def test_without_it_nothing_changes_and_a_known_initial_state_gains_nothing():
    A, B, C, W, V, P_0 = _system()
    K, P = kalman_gains(A, B, C, W, V, P_0)
    assert not np.any(K[0]) and np.array_equal(P[0], P_0)
    zero = np.zeros_like(P_0)
    K0, P0 = kalman_gains(A, B, C, W, V, zero)
    K1, P1 = kalman_gains(A, B, C, W, V, zero, measure_first=True)
    assert np.array_equal(K0, K1) and np.array_equal(P0, P1)   # P_0 = 0: K[0] = 0, the same bits
