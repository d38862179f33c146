"""The EnKF belief against an exact Kalman filter on a linear-Gaussian model, and its bookkeeping."""

import numpy as np
import pytest

from soc_cli.numerics.planning.enkf import draw_noise, propagate

N = 15
A = np.array([[0.9, 0.2, 0.0], [-0.1, 0.8, 0.3], [0.05, 0.0, 0.95]])
B = np.array([[1.0], [0.5], [-0.3]])
C = np.array([[1.0, -1.0, 0.5]])
X0 = np.array([1.0, -2.0, 0.5])
SIGMA0_STD = np.array([0.5, 1.0, 0.2])
W = np.array([[0.4]])
V = np.array([[0.3]])


class LinearModel:
    """``x' = A x + B u``, ``y = C x``, batch-first.

    Row by row with elementwise products (no BLAS), so that a row's bits do not depend on the
    batch it rides in.
    """

    n_x, n_u, n_y, dt = 3, 1, 1, 1.0

    def __init__(self):
        self.calls = 0

    def initial_state(self):
        return X0.copy()

    def step(self, x, u, k):
        self.calls += x.shape[0]
        return (x[:, None, :] * A[None]).sum(-1) + (u[:, None, :] * B[None]).sum(-1)

    def observe(self, x):
        return (x[:, None, :] * C[None]).sum(-1)


def _controls(C_=1, seed=4):
    rng = np.random.default_rng(seed)
    return rng.uniform(-1.0, 1.0, (C_, N, 1))


def _noise(m, seed):
    return draw_noise(np.random.default_rng(seed), m, N, SIGMA0_STD, np.sqrt(W), np.sqrt(V))


def _zero_state(k, mu, trace):
    return np.zeros(mu.shape[0])


def _zero_control(u):
    return np.zeros(u.shape[0])


def _kalman(u):
    """Exact KF conditioned on the noise-free nominal observations ``ybar_{k+1} = C x_nom_{k+1}``."""
    x_nom = np.empty((N + 1, 3))
    mean = np.empty((N + 1, 3))
    P = np.empty((N + 1, 3, 3))
    x_nom[0] = mean[0] = X0
    P[0] = np.diag(SIGMA0_STD**2)
    for k in range(N):
        x_nom[k + 1] = A @ x_nom[k] + B @ u[k]
        m_minus = A @ mean[k] + B @ u[k]
        P_minus = A @ P[k] @ A.T + B @ W @ B.T
        S = C @ P_minus @ C.T + V
        K = P_minus @ C.T @ np.linalg.inv(S)
        mean[k + 1] = m_minus + K @ (C @ x_nom[k + 1] - C @ m_minus)
        P[k + 1] = (np.eye(3) - K @ C) @ P_minus
    return x_nom, mean, P


@pytest.fixture(scope="module")
def truth():
    U = _controls()
    x_nom, mean, P = _kalman(U[0])
    return U, x_nom, mean, P


@pytest.fixture(scope="module")
def ensemble_study(truth):
    """RMS (over seeds, time, states) and max relative error of the EnKF std against the exact
    KF, and the max error of the mean, per ensemble size m."""
    U, x_nom, mean, P = truth
    std_exact = np.sqrt(np.einsum("kii->ki", P))
    out = {}
    for m in (100, 1000, 10000):
        rel, mean_errs = [], []
        for seed in range(4):
            r = propagate(LinearModel(), U, X0, _noise(m, seed), _zero_state, _zero_control, keep_first=True)
            rel.append(r.std / std_exact - 1)
            mean_errs.append(np.abs(r.mean - mean).max())
            if m == 100 and seed == 0:
                out["first"] = r
        rel = np.array(rel)
        out[m] = (np.sqrt(np.mean(rel**2)), max(mean_errs), np.abs(rel).max())
    return out


def test_belief_std_converges_to_exact_kalman_filter(ensemble_study):
    e100, e1000, e10000 = (ensemble_study[m][0] for m in (100, 1000, 10000))
    assert e10000 < 0.015
    assert ensemble_study[10000][2] < 0.05  # and no single time or state is off
    # Monte Carlo error ~ 1/sqrt(m): a factor sqrt(10) ~ 3.2 per decade (allow 2 to 6).
    assert 2.0 < e100 / e1000 < 6.0
    assert 2.0 < e1000 / e10000 < 6.0


def test_belief_mean_equals_exact_kalman_mean(ensemble_study, truth):
    # With noise centred across members and the nominal observations, the sampling error of the
    # mean is zero at every m, not only in the limit.
    scale = np.abs(truth[2]).max()
    for m in (100, 1000, 10000):
        assert ensemble_study[m][1] < 1e-12 * scale * N


def test_noise_free_trajectory_is_the_nominal_rollout(ensemble_study, truth):
    np.testing.assert_allclose(ensemble_study["first"].x, truth[1], rtol=1e-13, atol=1e-13)


def test_cost_is_sum_of_control_terms_exactly():
    U = _controls(3, seed=9)
    r = propagate(LinearModel(), U, X0, _noise(20, 0), _zero_state,
                  lambda u: np.sum(u * u, axis=-1))
    np.testing.assert_allclose(r.cost, np.sum(U**2, axis=(1, 2)), rtol=1e-13)


def test_state_cost_sees_k_1_to_N_and_the_belief(truth):
    U, x_nom, mean, P = truth
    seen = []

    def state_cost(k, mu, trace):
        seen.append(k)
        return mu.sum(axis=-1) + trace

    m = 10000
    r = propagate(LinearModel(), U, X0, _noise(m, 1), state_cost, _zero_control, keep_first=True)
    assert seen == list(range(1, N + 1))
    # The mean is exact; the trace is the sum of the per-state variances of the same belief.
    mean_part = mean[1:].sum()
    trace_part = np.einsum("kii->", P[1:])
    np.testing.assert_allclose(r.cost[0] - mean_part, np.sum(r.std[1:] ** 2), rtol=1e-10)
    np.testing.assert_allclose(r.cost[0] - mean_part, trace_part, rtol=0.03)


def test_model_steps_count_members_and_nominal():
    U = _controls(2)
    model = LinearModel()
    r = propagate(model, U, X0, _noise(7, 0), _zero_state, _zero_control)
    assert r.model_steps == model.calls == 2 * (7 + 1) * N


def _trace_cost(k, mu, trace):
    return trace + 0.1 * np.sum(mu**2, axis=-1)


def _u2(u):
    return np.sum(u * u, axis=-1)


def test_common_random_numbers_make_the_cost_deterministic():
    U = _controls(2)
    noise = _noise(30, 5)
    c1 = propagate(LinearModel(), U, X0, noise, _trace_cost, _u2).cost
    c2 = propagate(LinearModel(), U.copy(), X0, noise, _trace_cost, _u2).cost
    assert np.array_equal(c1, c2)
    again = propagate(LinearModel(), U, X0, _noise(30, 5), _trace_cost, _u2).cost
    assert np.array_equal(c1, again)
    other = propagate(LinearModel(), U, X0, _noise(30, 6), _trace_cost, _u2).cost
    assert np.all(other != c1)


def test_staggered_start_reuses_the_prefix():
    rng = np.random.default_rng(8)
    base = _controls(1)[0]
    starts = np.array([0, 0, 3, 3, 7, 14, N])
    U = np.repeat(base[None], starts.size, axis=0)
    for c, s in enumerate(starts[1:], start=1):
        U[c, s:] += rng.standard_normal((N - s, 1))  # differs from candidate 0 from s on
    noise = _noise(25, 2)
    model = LinearModel()
    staggered = propagate(model, U, X0, noise, _trace_cost, _u2, start=starts)
    full = propagate(LinearModel(), U, X0, noise, _trace_cost, _u2)
    np.testing.assert_allclose(staggered.cost, full.cost, rtol=1e-12)
    assert staggered.model_steps == model.calls == sum(N - s for s in starts) * 26
    assert staggered.cost[-1] == staggered.cost[0]  # start = N: nothing of it differs


def test_candidate_zero_is_bit_identical_alone_and_in_a_batch():
    U = _controls(5, seed=1)
    noise = _noise(40, 3)
    batch = propagate(LinearModel(), U, X0, noise, _trace_cost, _u2, keep_first=True)
    alone = propagate(LinearModel(), U[:1], X0, noise, _trace_cost, _u2, keep_first=True)
    assert batch.cost[0] == alone.cost[0]
    assert np.array_equal(batch.mean, alone.mean) and np.array_equal(batch.std, alone.std)


@pytest.mark.parametrize("start", [[1, 2], [0, 3, 2], [0, N + 1]])
def test_bad_start_is_refused(start):
    U = _controls(len(start))
    with pytest.raises(ValueError, match="start"):
        propagate(LinearModel(), U, X0, _noise(5, 0), _zero_state, _zero_control, start=np.array(start))


def test_draw_noise_shapes_centring_and_scale():
    m, N_, n_x = 4000, 6, 3
    W_sqrt = np.array([[1.0, 0.0], [0.5, 2.0]])
    V_sqrt = np.array([[0.3]])
    noise = draw_noise(np.random.default_rng(0), m, N_, SIGMA0_STD, W_sqrt, V_sqrt)
    assert noise.m == m
    assert noise.x0.shape == (m, n_x) and noise.w.shape == (N_, m, 2) and noise.v.shape == (N_ + 1, m, 1)
    for z in (noise.x0, noise.w, noise.v):
        assert np.abs(z.mean(axis=-2)).max() < 1e-14 * np.abs(z).max() * 10
    # Covariances of the draw approach the requested ones.
    np.testing.assert_allclose(noise.x0.std(axis=0, ddof=1), SIGMA0_STD, rtol=0.05)
    w = noise.w.reshape(-1, 2)
    np.testing.assert_allclose(np.cov(w.T), W_sqrt @ W_sqrt.T, atol=0.1)
    np.testing.assert_allclose(noise.v.std(), 0.3, rtol=0.05)


def test_draw_noise_same_seed_same_bits():
    a = draw_noise(np.random.default_rng(12), 5, 4, SIGMA0_STD, np.sqrt(W), np.sqrt(V))
    b = draw_noise(np.random.default_rng(12), 5, 4, SIGMA0_STD, np.sqrt(W), np.sqrt(V))
    assert all(np.array_equal(getattr(a, f), getattr(b, f)) for f in ("x0", "w", "v"))


def test_member_update_orders_agree_with_the_explicit_gain():
    """Both evaluation orders equal P^xy (P^y)^{-1} innov with the gain formed explicitly."""
    from soc_cli.numerics.planning.enkf import member_update

    rng = np.random.default_rng(3)
    a, m, n_x, n_y = 2, 7, 11, 3
    Ax = rng.standard_normal((a, m, n_x))
    Ay = rng.standard_normal((a, m, n_y))
    gain_in = rng.standard_normal((a, n_y, m))
    Pxy = np.einsum("amx,amy->axy", Ax, Ay) / (m - 1)
    explicit = np.einsum("axy,aym->amx", Pxy, gain_in)
    for via in ("outputs", "members", None):
        np.testing.assert_allclose(member_update(Ax, Ay, gain_in, via), explicit, rtol=1e-12, atol=1e-12)


def test_the_analysis_step_is_the_kalman_update_on_the_sample_covariance():
    """With linear observations ``Eo = E H'`` and centred perturbations, each member moves by the
    Kalman gain of the ensemble's sample covariance, ``K = P H' (H P H' + V)^{-1}`` (scipy's
    solve, formed explicitly here), and the analysis mean is the Kalman update of the mean."""
    from scipy.linalg import solve

    from soc_cli.errors import NumericalError
    from soc_cli.numerics.planning.enkf import enkf_analysis

    rng = np.random.default_rng(8)
    a, m, n_x, n_y = 3, 40, 6, 2
    H = rng.standard_normal((n_y, n_x))
    R = np.array([[0.5, 0.1], [0.1, 0.3]])
    E = rng.standard_normal((a, m, n_x)) + np.arange(n_x)
    v = rng.standard_normal((m, n_y)) @ np.linalg.cholesky(R).T
    v -= v.mean(axis=0)
    y = rng.standard_normal((a, n_y))
    Ea = enkf_analysis(E, E @ H.T, y, v, R)
    for i in range(a):
        P = np.cov(E[i], rowvar=False)
        K = solve(H @ P @ H.T + R, H @ P, assume_a="pos").T
        np.testing.assert_allclose(Ea[i], E[i] + (y[i] - (E[i] @ H.T + v)) @ K.T, rtol=1e-11, atol=1e-11)
        mean = E[i].mean(axis=0)
        np.testing.assert_allclose(Ea[i].mean(axis=0), mean + K @ (y[i] - H @ mean), rtol=1e-11, atol=1e-11)
    with pytest.raises(NumericalError, match="singular at k=4"):
        enkf_analysis(E, np.zeros((a, m, n_y)), y, np.zeros((m, n_y)), np.zeros((n_y, n_y)), k=4)
