"""Time-varying LQR and Kalman filter against scipy's DARE and brute-force stacked problems."""

import numpy as np
import pytest
from scipy.linalg import block_diag, solve_discrete_are

from soc_cli.errors import NumericalError
from soc_cli.numerics.control.lqg import kalman_gains, kalman_step, lqr_gains

# --- time-invariant system on a long horizon: steady state = DARE --------------------------


@pytest.fixture(scope="session")
def lti():
    rng = np.random.default_rng(7)
    r, n_u, n_y, N = 4, 2, 2, 400
    A = rng.standard_normal((r, r))
    A *= 1.05 / np.abs(np.linalg.eigvals(A)).max()  # unstable, generically stabilizable
    B = rng.standard_normal((r, n_u))
    C = rng.standard_normal((n_y, r))
    Q = C.T @ np.diag([1.0, 2.0]) @ C  # output weighting, as the design stage builds it
    R = np.diag([0.5, 2.0])
    W = np.array([[1.0, 0.3], [0.3, 0.5]])
    V = np.diag([0.2, 0.3])
    L, S = lqr_gains(np.repeat(A[None], N, 0), np.repeat(B[None], N, 0), Q, R, Q)
    K, P = kalman_gains(
        np.repeat(A[None], N, 0), np.repeat(B[None], N, 0), np.repeat(C[None], N + 1, 0),
        W, V, np.eye(r),
    )
    return dict(A=A, B=B, C=C, Q=Q, R=R, W=W, V=V, N=N, L=L, S=S, K=K, P=P)


def test_lqr_far_from_terminal_end_equals_dare_gain(lti):
    A, B, Q, R = lti["A"], lti["B"], lti["Q"], lti["R"]
    X = solve_discrete_are(A, B, Q, R)
    L_ss = np.linalg.solve(R + B.T @ X @ B, B.T @ X @ A)
    np.testing.assert_allclose(lti["L"][:200], np.broadcast_to(L_ss, (200,) + L_ss.shape),
                               rtol=0, atol=1e-8 * np.abs(L_ss).max())
    np.testing.assert_allclose(lti["S"][0], X, rtol=0, atol=1e-8 * np.abs(X).max())


def test_kalman_far_from_start_equals_filter_dare_gain(lti):
    A, B, C, W, V = lti["A"], lti["B"], lti["C"], lti["W"], lti["V"]
    P_minus = solve_discrete_are(A.T, C.T, B @ W @ B.T, V)  # predicted covariance
    K_ss = P_minus @ C.T @ np.linalg.inv(C @ P_minus @ C.T + V)
    P_ss = (np.eye(4) - K_ss @ C) @ P_minus
    np.testing.assert_allclose(lti["K"][200:], np.broadcast_to(K_ss, (201,) + K_ss.shape),
                               rtol=0, atol=1e-8 * np.abs(K_ss).max())
    np.testing.assert_allclose(lti["P"][-1], P_ss, rtol=0, atol=1e-8 * np.abs(P_ss).max())
    assert not np.any(lti["K"][0])


def test_riccati_residuals_vanish_at_every_step(lti):
    A, B, C, Q, R, W, V = (lti[name] for name in "A B C Q R W V".split())
    S, P = lti["S"], lti["P"]
    for k in range(lti["N"]):
        # LQR in the textbook difference form, not the code's A'S(A - BL) form.
        Sn = S[k + 1]
        rhs = Q + A.T @ Sn @ A - A.T @ Sn @ B @ np.linalg.inv(R + B.T @ Sn @ B) @ B.T @ Sn @ A
        assert np.abs(S[k] - rhs).max() <= 1e-10 * np.abs(rhs).max()
        # Kalman in information form: P^{-1} = P_minus^{-1} + C' V^{-1} C.
        P_minus = A @ P[k] @ A.T + B @ W @ B.T
        info = np.linalg.inv(P_minus) + C.T @ np.linalg.inv(V) @ C
        assert np.abs(P[k + 1] @ info - np.eye(4)).max() <= 1e-10


def test_cost_to_go_and_covariance_are_symmetric_psd(lti):
    for X in (lti["S"], lti["P"]):
        np.testing.assert_array_equal(X, X.transpose(0, 2, 1))
        w = np.linalg.eigvalsh(X)
        assert np.all(w[:, 0] >= -1e-12 * np.abs(w).max())


# --- time-varying tiny system: brute force over the whole horizon -------------------------


def _tiny_tv(padded):
    """r = 2, N = 5, n_u = 2, n_y = 1; ``padded`` gives a time-varying order 0, 1, 2, 2, ..."""
    rng = np.random.default_rng(11)
    N, r, n_u, n_y = 5, 2, 2, 1
    A = rng.standard_normal((N, r, r))
    B = rng.standard_normal((N, r, n_u))
    C = rng.standard_normal((N + 1, n_y, r))
    if padded:
        # As TV-ERA stores it: n_0 = 0, n_1 = 1, then 2; unused rows/columns are zero.
        A[0] = 0.0
        C[0] = 0.0
        B[0, 1] = 0.0
        A[1, :, 1] = 0.0
        C[1, :, 1] = 0.0
    G = rng.standard_normal((N, r, r))
    Q = G @ G.transpose(0, 2, 1)
    if padded:
        Q[0] = 0.0  # Q_k = C_k' Q_y C_k vanishes on the unused coordinates
        Q[1, 1, :] = Q[1, :, 1] = 0.0
    Q_N = np.outer([1.0, -2.0], [1.0, -2.0])  # PSD, singular
    H = rng.standard_normal((N, n_u, n_u))
    R = H @ H.transpose(0, 2, 1) + 0.1 * np.eye(n_u)
    W = np.array([[1.0, 0.4], [0.4, 0.8]])
    V = np.array([[0.3]])
    return dict(N=N, A=A, B=B, C=C, Q=Q, Q_N=Q_N, R=R, W=W, V=V)


def _transition(A, k, j):
    out = np.eye(A.shape[1])
    for i in range(j, k):
        out = A[i] @ out
    return out


@pytest.mark.parametrize("padded", [False, True])
def test_lqr_cost_to_go_equals_stacked_least_squares_minimum(padded):
    sys = _tiny_tv(padded)
    A, B, Q, R, Q_N, N = sys["A"], sys["B"], sys["Q"], sys["R"], sys["Q_N"], sys["N"]
    r, n_u = B.shape[1:]
    L, S = lqr_gains(A, B, Q, R, Q_N)
    for k0 in range(N):
        steps = N - k0
        # x_{k0 .. N} = F x0 + G u_{k0 .. N-1}
        F = np.vstack([_transition(A, k, k0) for k in range(k0, N + 1)])
        G = np.zeros(((steps + 1) * r, steps * n_u))
        for k in range(k0 + 1, N + 1):
            for j in range(k0, k):
                G[(k - k0) * r : (k - k0 + 1) * r, (j - k0) * n_u : (j - k0 + 1) * n_u] = (
                    _transition(A, k, j + 1) @ B[j]
                )
        Qbig = block_diag(*Q[k0:], Q_N)
        Rbig = block_diag(*R[k0:])
        # Minimizing over u: a least-squares problem in the weighted norms.
        Hess = G.T @ Qbig @ G + Rbig
        u_gain = np.linalg.lstsq(Hess, G.T @ Qbig @ F, rcond=None)[0]  # u* = -u_gain x0
        M = F.T @ Qbig @ F - F.T @ Qbig @ G @ u_gain
        np.testing.assert_allclose(S[k0], M, rtol=0, atol=1e-10 * np.abs(M).max())
        np.testing.assert_allclose(L[k0], u_gain[:n_u], rtol=0, atol=1e-10 * np.abs(u_gain).max())
    if padded:
        assert not np.any(L[0])  # nothing to feed back at k = 0 (n_0 = 0)
        assert not np.any(S[0])


def _stacked_gaussian(sys, P_0):
    """Linear maps from z = (x_0, w_0..w_{N-1}, v_1..v_N) to x_k and y_k, and Cov(z)."""
    A, B, C, N = sys["A"], sys["B"], sys["C"], sys["N"]
    r, n_u = B.shape[1:]
    n_y = C.shape[1]
    n_z = r + N * n_u + N * n_y
    Mx = np.zeros((N + 1, r, n_z))
    Mx[0, :, :r] = np.eye(r)
    My = np.zeros((N + 1, n_y, n_z))
    for k in range(N):
        Mx[k + 1] = A[k] @ Mx[k]
        Mx[k + 1, :, r + k * n_u : r + (k + 1) * n_u] += B[k]
        My[k + 1] = C[k + 1] @ Mx[k + 1]
        My[k + 1, :, r + N * n_u + k * n_y : r + N * n_u + (k + 1) * n_y] = np.eye(n_y)
    cov_z = block_diag(P_0, *[sys["W"]] * N, *[sys["V"]] * N)
    return Mx, My, cov_z


def _condition(cov_z, M, Y):
    """Cov(M z | Y z) and the regression matrix Cov(Mz, Yz) Cov(Yz)^{-1}."""
    if Y.shape[0] == 0:
        return M @ cov_z @ M.T, np.zeros((M.shape[0], 0))
    gain = np.linalg.solve(Y @ cov_z @ Y.T, Y @ cov_z @ M.T).T
    return M @ cov_z @ M.T - gain @ Y @ cov_z @ M.T, gain


@pytest.mark.parametrize("padded", [False, True])
@pytest.mark.parametrize("initial", ["zero", "random"])
def test_kalman_covariance_and_gain_equal_exact_gaussian_conditioning(padded, initial):
    sys = _tiny_tv(padded)
    N, r = sys["N"], sys["A"].shape[1]
    P_0 = np.zeros((r, r)) if initial == "zero" else np.array([[2.0, 0.5], [0.5, 1.0]])
    K, P = kalman_gains(sys["A"], sys["B"], sys["C"], sys["W"], sys["V"], P_0)
    Mx, My, cov_z = _stacked_gaussian(sys, P_0)
    for k in range(1, N + 1):
        Y_past = My[1:k].reshape(-1, cov_z.shape[0])
        P_true, _ = _condition(cov_z, Mx[k], np.vstack([Y_past, My[k]]))
        np.testing.assert_allclose(P[k], P_true, rtol=0, atol=1e-10 * max(1.0, np.abs(P_true).max()))
        # K[k] is the regression of x_k on the new measurement y_k given the earlier ones.
        joint, _ = _condition(cov_z, np.vstack([Mx[k], My[k]]), Y_past)
        K_true = np.linalg.solve(joint[r:, r:], joint[r:, :r]).T
        np.testing.assert_allclose(K[k], K_true, rtol=0, atol=1e-10 * max(1.0, np.abs(K_true).max()))
    np.testing.assert_array_equal(P[0], P_0)
    assert not np.any(K[0])


def test_kalman_step_gives_exact_conditional_mean():
    sys = _tiny_tv(padded=False)
    A, B, C, N = sys["A"], sys["B"], sys["C"], sys["N"]
    r, n_u = B.shape[1:]
    P_0 = np.array([[2.0, 0.5], [0.5, 1.0]])
    K, _ = kalman_gains(A, B, C, sys["W"], sys["V"], P_0)
    Mx, My, cov_z = _stacked_gaussian(sys, P_0)
    rng = np.random.default_rng(3)
    runs = 7
    z = rng.multivariate_normal(np.zeros(cov_z.shape[0]), cov_z, size=runs)
    du = rng.standard_normal((N, runs, n_u))
    # Known inputs add a deterministic response on top of the noise response.
    x_det = np.zeros((N + 1, runs, r))
    for k in range(N):
        x_det[k + 1] = x_det[k] @ A[k].T + du[k] @ B[k].T
    dy = np.einsum("kyz,rz->kry", My, z) + np.einsum("kyx,krx->kry", C, x_det)
    da_hat = np.zeros((runs, r))
    for k in range(N):
        da_hat = kalman_step(da_hat, du[k], dy[k + 1], A[k], B[k], C[k + 1], K[k + 1])
        Y = My[1 : k + 2].reshape(-1, cov_z.shape[0])
        _, gain = _condition(cov_z, Mx[k + 1], Y)
        y_noise = (dy[1 : k + 2] - np.einsum("kyx,krx->kry", C[1 : k + 2], x_det[1 : k + 2]))
        mean = x_det[k + 1] + y_noise.transpose(1, 0, 2).reshape(runs, -1) @ gain.T
        np.testing.assert_allclose(da_hat, mean, rtol=0, atol=1e-10)


# --- breakdowns and bad input --------------------------------------------------------------


def test_unobserved_step_with_zero_measurement_noise_names_k():
    sys = _tiny_tv(padded=False)
    C = sys["C"].copy()
    C[3] = 0.0
    with pytest.raises(NumericalError, match=r"kalman_gains.*k=3.*innovation"):
        kalman_gains(sys["A"], sys["B"], C, sys["W"], np.zeros((1, 1)), np.eye(2))


def test_non_finite_model_is_a_numerical_error():
    sys = _tiny_tv(padded=False)
    A = sys["A"].copy()
    A[2, 0, 1] = np.nan
    with pytest.raises(NumericalError, match=r"A\[k=2\]"):
        lqr_gains(A, sys["B"], sys["Q"], sys["R"], sys["Q_N"])
    with pytest.raises(NumericalError, match=r"A\[k=2\]"):
        kalman_gains(A, sys["B"], sys["C"], sys["W"], sys["V"], np.eye(2))


def test_singular_control_hessian_names_k():
    sys = _tiny_tv(padded=False)
    B = sys["B"].copy()
    B[2] = 0.0
    R = sys["R"].copy()
    R[2] = 0.0
    with pytest.raises(NumericalError, match=r"lqr_gains.*k=2.*R \+ B'S B.*R must be positive definite"):
        lqr_gains(sys["A"], B, sys["Q"], R, sys["Q_N"])


def test_indefinite_weights_are_caught():
    sys = _tiny_tv(padded=False)
    with pytest.raises(NumericalError, match="k=5.*indefinite"):
        lqr_gains(sys["A"], sys["B"], sys["Q"], sys["R"], -np.eye(2))
    with pytest.raises(NumericalError, match="k=0.*indefinite"):
        kalman_gains(sys["A"], sys["B"], sys["C"], sys["W"], sys["V"], -np.eye(2))


def test_single_matrix_weights_broadcast_over_time():
    sys = _tiny_tv(padded=False)
    Q, R = sys["Q"][0], sys["R"][0]
    L1, S1 = lqr_gains(sys["A"], sys["B"], Q, R, sys["Q_N"])
    L2, S2 = lqr_gains(sys["A"], sys["B"], np.repeat(Q[None], 5, 0), np.repeat(R[None], 5, 0),
                       sys["Q_N"])
    np.testing.assert_array_equal(L1, L2)
    np.testing.assert_array_equal(S1, S2)


@pytest.mark.parametrize(
    ("routine", "name", "bad"),
    [
        ("lqr_gains", "B", lambda s: dict(B=s["B"][:, :, :1][:4])),
        ("lqr_gains", "Q", lambda s: dict(Q=np.eye(3))),
        ("lqr_gains", "R", lambda s: dict(R=np.eye(3))),
        ("lqr_gains", "Q_N", lambda s: dict(Q_N=np.eye(3))),
        ("lqr_gains", "A", lambda s: dict(A=s["A"][:, :, :1])),
        ("kalman_gains", "C", lambda s: dict(C=s["C"][:5])),
        ("kalman_gains", "V", lambda s: dict(V=np.eye(2))),
        ("kalman_gains", "W", lambda s: dict(W=np.eye(3))),
        ("kalman_gains", "P_0", lambda s: dict(P_0=np.eye(3))),
    ],
)
def test_bad_shapes_are_value_errors_naming_the_array(routine, name, bad):
    sys = _tiny_tv(padded=False)
    if routine == "lqr_gains":
        args = dict(A=sys["A"], B=sys["B"], Q=sys["Q"], R=sys["R"], Q_N=sys["Q_N"])
        args.update(bad(sys))
        with pytest.raises(ValueError, match=rf"lqr_gains: {name} must have shape"):
            lqr_gains(**args)
    else:
        args = dict(A=sys["A"], B=sys["B"], C=sys["C"], W=sys["W"], V=sys["V"], P_0=np.eye(2))
        args.update(bad(sys))
        with pytest.raises(ValueError, match=rf"kalman_gains: {name} must have shape"):
            kalman_gains(**args)


def test_rows_times_is_the_product_and_keeps_each_rows_bits_across_batch_sizes():
    from soc_cli.numerics.batching import TILE, rows_times

    rng = np.random.default_rng(5)
    X = rng.standard_normal((7 * TILE + 13, 37))
    M = rng.standard_normal((29, 37))
    full = rows_times(X, M)
    np.testing.assert_allclose(full, X @ M.T, rtol=1e-13, atol=1e-12)
    for R in (TILE, 3 * TILE, 7 * TILE + 13):       # batches that start at multiples of TILE
        for lo in range(0, X.shape[0], R):
            np.testing.assert_array_equal(rows_times(X[lo:lo + R], M), full[lo:lo + R])
