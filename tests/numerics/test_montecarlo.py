"""Monte Carlo and the oracle's linearization against exact linear-Gaussian results."""

import numpy as np
import pytest

from soc_cli.numerics.cost import TaskCost
from soc_cli.numerics.simulation.linearize import jacobians
from soc_cli.numerics.control.lqg import kalman_gains, lqr_gains
from soc_cli.numerics.control.controllers import LQGController, OpenLoop
from soc_cli.numerics.simulation.montecarlo import BLOCK
from tests.numerics.runs import simulate_arrays as simulate
from tests.plugins.linear import LinearChain

N = 20


@pytest.fixture(scope="module")
def chain():
    m = LinearChain(n=4, n_u=2, n_y=2, decay=0.8, seed=3)
    u = np.full((N, m.n_u), 0.5)
    x = m.nominal(u)
    return m, x, u, m.observe(x)


def task_cost(m, x_nom, band=None):
    return TaskCost.build(target=x_nom[-1], N=N, dt=m.dt, hold_start=0.0, transient_weight=1.0,
                          hold_weight=1.0, control_weight=0.1, covariance_weight=0.0, band=band,
                          u_lower=None, u_upper=None)


def exact_lqg_moments(A, B, C, L, K, W, V, x_dev0_cov):
    """Covariance of (dx_k, dx_hat_k) of the closed loop, propagated exactly."""
    n = A.shape[1]
    Sigma = np.zeros((2 * n, 2 * n))
    Sigma[:n, :n] = x_dev0_cov
    out = [Sigma]
    for k in range(N):
        # dx' = A dx - B L xh + B w;  xh' = (I - K C)(A - B L) xh + K (C dx' + v)
        #     = K C A dx + [(I - K C)(A - B L) - K C B L] xh + K C B w + K v
        Kc, Cn = K[k + 1], C[k + 1]
        M = np.block([[A[k], -B[k] @ L[k]],
                      [Kc @ Cn @ A[k], (np.eye(n) - Kc @ Cn) @ (A[k] - B[k] @ L[k]) - Kc @ Cn @ B[k] @ L[k]]])
        G = np.block([[B[k], np.zeros((n, V.shape[0]))], [Kc @ Cn @ B[k], Kc]])
        noise = np.block([[W, np.zeros((W.shape[0], V.shape[0]))], [np.zeros((V.shape[0], W.shape[0])), V]])
        Sigma = M @ Sigma @ M.T + G @ noise @ G.T
        out.append(Sigma)
    return np.array(out)


def test_open_loop_spread_matches_the_exact_covariance(chain):
    """Open loop on a linear model: dx_{k+1} = A dx_k + B w_k, so Cov dx_k is known exactly."""
    m, x, u, y = chain
    W = np.diag([0.04, 0.09])
    runs = 4000
    st = simulate(m, OpenLoop(m.n_u), x, u, y, task_cost(m, x), runs, 5, np.zeros(m.n_x),
                  np.sqrt(W), 0.1 * np.eye(m.n_y), batch=1000)
    P = np.zeros((m.n_x, m.n_x))
    stds = [np.zeros(m.n_x)]
    for _ in range(N):
        P = m.A @ P @ m.A.T + m.B @ W @ m.B.T
        stds.append(np.sqrt(np.diag(P)))
    stds = np.array(stds)
    # Sample standard deviation of 4000 Gaussian draws: relative error ~ 1/sqrt(2 * 4000) = 1.1 %.
    np.testing.assert_allclose(st.error_std[1:], stds[1:], rtol=0.05)
    assert np.abs(st.error_mean[1:]).max() < 5 * stds[1:].max() / np.sqrt(runs)


def test_lqg_cost_matches_the_exact_expectation(chain):
    """The realized mean cost of the closed loop equals the exact expectation from the moments."""
    m, x, u, y = chain
    W, V = 0.05 * np.eye(m.n_u), 0.02 * np.eye(m.n_y)
    A = np.repeat(m.A[None], N, 0)
    B = np.repeat(m.B[None], N, 0)
    C = np.repeat(m.C[None], N + 1, 0)
    Q = np.repeat(np.eye(m.n_x)[None], N, 0) / m.n_x
    R = 0.1 * np.eye(m.n_u)
    L, _ = lqr_gains(A, B, Q, R, np.eye(m.n_x) / m.n_x)
    K, _ = kalman_gains(A, B, C, W, V, np.zeros((m.n_x, m.n_x)))
    cost = task_cost(m, x)
    runs = 4000
    st = simulate(m, LQGController(A, B, C, L, K), x, u, y, cost, runs, 11, np.zeros(m.n_x),
                  np.sqrt(W), np.sqrt(V), batch=1000)
    Sig = exact_lqg_moments(A, B, C, L, K, W, V, np.zeros((m.n_x, m.n_x)))
    n = m.n_x
    expected = 0.0
    for k in range(N):
        # Nominal part plus the variance parts: E||x - t||^2 = ||x_nom - t||^2 + tr Cov dx;
        # u = u_nom - L xh: E||u||^2 = ||u_nom||^2 + tr(L Cov xh L').
        dev = x[k + 1] - cost.target
        expected += cost.weights[k + 1] * (dev @ dev + np.trace(Sig[k + 1][:n, :n])) / n
        expected += cost.control_weight * (u[k] @ u[k] + np.trace(L[k] @ Sig[k][n:, n:] @ L[k].T))
    se = st.cost.std(ddof=1) / np.sqrt(runs)
    assert abs(st.cost.mean() - expected) < 4 * se
    # The filter is unbiased: the mean error stays at zero within the sampling error.
    assert np.abs(st.error_mean).max() < 5 * st.error_std.max() / np.sqrt(runs)


def hold_cost(m, x):
    """The chain's task with a band over its last three steps (some runs in it, some out)."""
    return TaskCost.build(target=x[-1], N=N, dt=m.dt, hold_start=(N - 3) * m.dt, transient_weight=1.0,
                          hold_weight=1.0, control_weight=0.1, covariance_weight=0.0, band=0.4,
                          u_lower=None, u_upper=None)


def test_results_do_not_depend_on_the_batch_size(chain):
    m, x, u, y = chain
    cost = hold_cost(m, x)
    args = (m, OpenLoop(m.n_u), x, u, y, cost, 3 * BLOCK + 7, 2, np.full(m.n_x, 0.1),
            0.2 * np.eye(m.n_u), 0.1 * np.eye(m.n_y))
    a = simulate(*args, batch=BLOCK)
    b = simulate(*args, batch=10 * BLOCK)
    for name in ("cost", "in_band", "error_mean", "error_std", "first_run_error", "control_mean"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert 0 < a.in_band.mean() < 1


@pytest.mark.parametrize("count", [2, 3])
def test_results_do_not_depend_on_the_thread_count(chain, monkeypatch, count):
    """The statistics sweep and the block sums' additions split by states over threads (every
    split taken: the threshold is for speed only) give the one-thread bits."""
    from soc_cli.numerics import threads

    m, x, u, y = chain
    cost = hold_cost(m, x)
    args = (m, OpenLoop(m.n_u), x, u, y, cost, 2 * BLOCK + 7, 2, np.full(m.n_x, 0.1),
            0.2 * np.eye(m.n_u), 0.1 * np.eye(m.n_y))
    with threads.use_threads(1):
        a = simulate(*args, batch=2 * BLOCK)
    for name in ("MIN_UPDATES", "READ_UPDATES", "COPY_UPDATES", "PRODUCT_UPDATES"):
        monkeypatch.setattr(threads, name, 1)
    with threads.use_threads(count):
        b = simulate(*args, batch=2 * BLOCK)
    for name in ("cost", "in_band", "error_mean", "error_std", "first_run_error", "control_mean", "cost_parts"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


def test_jacobians_of_a_linear_model_are_its_matrices(chain):
    m, x, u, _ = chain
    A, B, C, steps = jacobians(m, x, u)
    assert np.abs(A - m.A).max() < 1e-8
    assert np.abs(B - m.B).max() < 1e-8
    assert np.abs(C - m.C).max() < 1e-8
    assert steps == N * 2 * (m.n_x + m.n_u)


def test_jacobians_of_heat1d_match_a_directional_derivative():
    """Nonlinear check: A_k v equals (f(x + t v) - f(x - t v)) / 2t for a random direction."""
    from soc_cli.models.heat1d import Heat1D

    m = Heat1D(n=12)
    x = np.linspace(100.0, 150.0, m.n_x)[None].repeat(3, 0)
    u = np.ones((2, m.n_u))
    A, B, _, _ = jacobians(m, x, u)
    v = np.random.default_rng(0).standard_normal(m.n_x)
    t = 1e-4
    fd = (m.step(x[:1] + t * v, u[:1], 0) - m.step(x[:1] - t * v, u[:1], 0))[0] / (2 * t)
    np.testing.assert_allclose(A[0] @ v, fd, rtol=1e-6, atol=1e-8)


class _Recorder:
    """A model wrapper that keeps every input it is stepped with."""

    def __init__(self, model):
        self.model, self.inputs = model, []

    def step(self, x, u, k):
        self.inputs.append(u.copy())
        return self.model.step(x, u, k)

    def observe(self, x):
        return self.model.observe(x)


class _Scripted:
    """Commands ``du[k]`` (the same for every run), recording what it is told was applied."""

    def __init__(self, du):
        self.du, self.told = du, []

    def reset(self, runs):
        self.runs = runs

    def control(self, k):
        return np.repeat(self.du[k][None], self.runs, axis=0)

    def update(self, k, du, dy_next):
        self.told.append(du.copy())


def test_saturation_clips_the_command_before_the_noise_and_tells_the_controller(chain):
    m, x, u, y = chain
    rng = np.random.default_rng(0)
    du = rng.normal(scale=1.0, size=(N, m.n_u))          # u = 0.5 + du: about a third below 0
    lower, upper = np.zeros(m.n_u), np.array([1.0, np.inf])
    W_sqrt = 0.3 * np.eye(m.n_u)
    runs = BLOCK
    rec, ctl = _Recorder(m), _Scripted(du)
    st = simulate(rec, ctl, x, u, y, task_cost(m, x), runs, 7, np.zeros(m.n_x), W_sqrt, 0.1 * np.eye(m.n_y),
                  batch=runs, bounds=(lower, upper))
    applied = np.clip(u + du, lower, upper)                # independent of the code under test
    from soc_cli.numerics.simulation.montecarlo import RunNoise
    noise = RunNoise.draw(7, 0, runs, runs, N, np.zeros(m.n_x), W_sqrt, 0.1 * np.eye(m.n_y))
    for k in range(N):
        np.testing.assert_allclose(ctl.told[k], np.repeat((applied[k] - u[k])[None], runs, axis=0), atol=1e-15)
        np.testing.assert_allclose(rec.inputs[k], applied[k] + noise.w[k], atol=1e-14)   # noise after the clip
    clipped = (u + du != applied)
    np.testing.assert_array_equal(st.saturated, clipped * runs)
    assert st.saturated_fraction == pytest.approx(clipped.mean())
    assert 0.1 < st.saturated_fraction < 0.6
    np.testing.assert_allclose(st.control_mean, applied, atol=1e-12)   # the applied command is what counts
    # The cost charges the applied command (not the commanded one): with no state weight, every
    # run's cost is control_weight sum_k ||applied_k||^2.
    controls_only = TaskCost.build(target=x[-1], N=N, dt=m.dt, hold_start=0.0, transient_weight=0.0,
                                   hold_weight=0.0, control_weight=0.1, covariance_weight=0.0, band=None,
                                   u_lower=None, u_upper=None)
    st = simulate(m, _Scripted(du), x, u, y, controls_only, runs, 7, np.zeros(m.n_x), W_sqrt,
                  0.1 * np.eye(m.n_y), batch=runs, bounds=(lower, upper))
    np.testing.assert_allclose(st.cost, 0.1 * np.sum(applied**2), rtol=1e-13)
    assert not np.isclose(0.1 * np.sum(applied**2), 0.1 * np.sum((u + du) ** 2))


def test_a_command_on_its_bound_up_to_rounding_is_no_saturation(chain):
    """An MPC's move is ``b - u_nom``, and ``u_nom + (b - u_nom)`` lands an ulp past ``b`` for
    some ``b``: clipped, but not counted; a command past the bound by more is counted."""
    m, x, _, y = chain
    rng = np.random.default_rng(4)
    u = rng.uniform(-9.0, 9.0, (N, m.n_u))
    lower, upper = np.array([-7.3, -15.5]), np.array([7.3, 20.0])
    on = np.where(rng.random((N, m.n_u)) < 0.5, lower, upper)            # each command on one of its bounds
    overshoot = (u + (on - u)) != on
    assert overshoot.any()                                              # rounding does land past b here
    st = simulate(m, _Scripted(on - u), x, u, y, task_cost(m, x), BLOCK, 7, np.zeros(m.n_x),
                  0.1 * np.eye(m.n_u), 0.1 * np.eye(m.n_y), batch=BLOCK, bounds=(lower, upper))
    assert st.saturated_fraction == 0.0
    beyond = on + np.where(on == lower, -1e-9, 1e-9) * np.abs(on)
    st = simulate(m, _Scripted(beyond - u), x, u, y, task_cost(m, x), BLOCK, 7, np.zeros(m.n_x),
                  0.1 * np.eye(m.n_u), 0.1 * np.eye(m.n_y), batch=BLOCK, bounds=(lower, upper))
    assert st.saturated_fraction == 1.0


def test_bounds_that_never_bind_change_no_bit(chain):
    m, x, u, y = chain
    A, B, C, _ = jacobians(m, x, u)
    L, _ = lqr_gains(A, B, np.eye(m.n_x), 0.1 * np.eye(m.n_u), np.eye(m.n_x))
    K, _ = kalman_gains(A, B, C, 0.04 * np.eye(m.n_u), 0.01 * np.eye(m.n_y), np.zeros((m.n_x, m.n_x)))
    args = (x, u, y, task_cost(m, x), 100, 3, np.zeros(m.n_x), 0.2 * np.eye(m.n_u), 0.1 * np.eye(m.n_y))
    free = simulate(m, LQGController(A, B, C, L, K), *args, batch=100)
    wide = simulate(m, LQGController(A, B, C, L, K), *args, batch=100,
                    bounds=(np.full(m.n_u, -1e6), np.full(m.n_u, 1e6)))
    np.testing.assert_array_equal(free.cost, wide.cost)
    np.testing.assert_array_equal(free.error_std, wide.error_std)
    assert wide.saturated_fraction == 0.0 and free.saturated_fraction == 0.0


def test_each_runs_noise_is_its_child_of_the_seed_whatever_the_batch():
    """Run ``i`` draws from ``SeedSequence(seed).spawn(total)[i]`` (numpy's own children, the
    truth), in whatever batch ``[lo, hi)`` it is drawn: ``w``, ``v``, then the initial deviation."""
    from soc_cli.numerics.simulation.montecarlo import RunNoise
    seed, total, N, n_x = 11, 230, 4, 5
    std, W_sqrt, V_sqrt = np.linspace(0.5, 1.5, n_x), np.array([[0.3, 0.0], [0.1, 0.2]]), 0.1 * np.eye(3)
    children = np.random.SeedSequence(seed).spawn(total)
    for lo, hi in [(0, 50), (150, 230), (199, 201)]:
        got = RunNoise.draw(seed, lo, hi, total, N, std, W_sqrt, V_sqrt)
        for r, i in enumerate(range(lo, hi)):
            g = np.random.default_rng(children[i])
            assert np.array_equal(got.w[:, r], g.standard_normal((N, 2)) @ W_sqrt.T)
            assert np.array_equal(got.v[:, r], g.standard_normal((N + 1, 3)) @ V_sqrt.T)
            assert np.array_equal(got.x0[r], g.standard_normal(n_x) * std)
