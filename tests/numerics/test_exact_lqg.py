"""The exact finite-horizon LQG with shared process/sensor noise, against independent truth:
scipy's DARE (stationary gains and covariance, the cross-covariance term included), the two
analytic routes to the expected cost against each other, and Monte Carlo against both."""

import dataclasses

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from soc_cli.errors import NumericalError
from soc_cli.numerics.control.exact_lqg import (LQGSystem, exact_lqg, measurement_floor, simulate_exact_lqg,
                                                stabilizing_terminal_weight)


def system(seed=3, n_x=4, n_u=2, n_y=2, n_w=3, rho=1.05):
    """A random unstable system whose w drives both the state and the sensors (G, H share w)."""
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n_x, n_x))
    A *= rho / np.abs(np.linalg.eigvals(A)).max()
    B = rng.standard_normal((n_x, n_u))
    C = rng.standard_normal((n_y, n_x))
    C1 = rng.standard_normal((3, n_x))
    D12 = rng.standard_normal((3, n_u))
    G = rng.standard_normal((n_x, n_w))
    H = 0.5 * rng.standard_normal((n_y, n_w))
    return dict(A=A, B=B, C=C, Q=C1.T @ C1 + 0.1 * np.eye(n_x), R=D12.T @ D12, S=C1.T @ D12, G=G, H=H,
                Sigma_w=np.diag([0.3, 0.2, 0.1][:n_w]), Sigma_v=0.05 * np.eye(n_y),
                m0=rng.standard_normal(n_x), Sigma0=0.4 * np.eye(n_x))


def test_long_horizon_gains_and_covariance_are_the_dares():
    p = system()
    N = 400
    sol = exact_lqg(LQGSystem(**p), N=N)
    A, B, C, Q, R, S, G, H = (p[k] for k in "A B C Q R S G H".split())
    X = solve_discrete_are(A, B, Q, R, s=S)
    Gx = R + B.T @ X @ B
    assert np.allclose(sol.P[0], X, rtol=1e-9, atol=1e-9 * np.abs(X).max())
    assert np.allclose(sol.L[0], np.linalg.solve(Gx, B.T @ X @ A + S.T), rtol=1e-9, atol=1e-10)
    assert np.allclose(sol.F[0], np.linalg.solve(Gx, B.T @ X @ G), rtol=1e-9, atol=1e-10)
    # the filter: predicted covariance -> DARE(A', C', W, V, s=M) with the cross-covariance M
    W = G @ p["Sigma_w"] @ G.T
    V = H @ p["Sigma_w"] @ H.T + p["Sigma_v"]
    M = G @ p["Sigma_w"] @ H.T
    Sigma = solve_discrete_are(A.T, C.T, W, V, s=M)
    assert np.allclose(sol.Sigma[N], Sigma, rtol=1e-9, atol=1e-9 * np.abs(Sigma).max())
    E = C @ Sigma @ C.T + V
    assert np.allclose(sol.Kx[-1], Sigma @ C.T @ np.linalg.inv(E), rtol=1e-8, atol=1e-10)
    assert np.allclose(sol.Kw[-1], p["Sigma_w"] @ H.T @ np.linalg.inv(E), rtol=1e-8, atol=1e-10)
    # without the correlation, the same DARE with s = 0 differs: the test sees the cross term
    assert not np.allclose(Sigma, solve_discrete_are(A.T, C.T, W, V), rtol=1e-3)


def test_backward_and_forward_expected_costs_agree():
    p = system()
    Q_N = 2.0 * np.eye(4)
    sol = exact_lqg(LQGSystem(**p), N=60, Q_N=Q_N)
    assert abs(sol.expected_cost - (sol.stage_cost + sol.terminal_cost)) <= 1e-10 * sol.expected_cost
    assert sol.terminal_cost > 0 and sol.stage_costs.shape == (60,)


def test_monte_carlo_mean_is_the_analytic_expected_cost():
    p = system()
    Q_N = np.eye(4)
    N, runs = 30, 20000
    sol = exact_lqg(LQGSystem(**p), N=N, Q_N=Q_N)
    stage, terminal, x_N = simulate_exact_lqg(sol, LQGSystem(**p), runs=runs, rng=np.random.default_rng(11),
                                              Q_N=Q_N)
    total = stage + terminal
    se = total.std(ddof=1) / np.sqrt(runs)
    assert abs(total.mean() - sol.expected_cost) <= 4 * se
    assert abs(stage.mean() - sol.stage_cost) <= 4 * stage.std(ddof=1) / np.sqrt(runs)
    assert x_N.shape == (runs, 4)
    # the same runs without the input's reaction to the news about w_k (F = 0) cost more: the
    # exact optimum is not the usual LQG when sensor and process noise are correlated
    plain = dataclasses.replace(sol, F=np.zeros_like(sol.F))
    stage0, terminal0, _ = simulate_exact_lqg(plain, LQGSystem(**p), runs=runs, rng=np.random.default_rng(11),
                                              Q_N=Q_N)
    diff = stage0 + terminal0 - total
    assert diff.mean() > 4 * diff.std(ddof=1) / np.sqrt(runs)


def test_the_system_is_checked_once_and_names_the_wrong_array():
    p = system()
    sys_ = LQGSystem(**{**p, "S": None, "m0": p["m0"][:, None]})
    assert sys_.S.shape == (4, 2) and not sys_.S.any() and sys_.m0.shape == (4,)
    assert (sys_.n_x, sys_.n_u, sys_.n_y, sys_.n_w) == (4, 2, 2, 3)
    assert LQGSystem(**p).A is p["A"]       # a float64 array is kept as it is
    with pytest.raises(ValueError, match=r"LQGSystem: H must have shape \(2, 3\), found \(2, 2\)"):
        LQGSystem(**{**p, "H": np.zeros((2, 2))})
    with pytest.raises(ValueError, match=r"LQGSystem: Sigma_v must have shape \(2, 2\), found \(3, 3\)"):
        LQGSystem(**{**p, "Sigma_v": np.eye(3)})
    with pytest.raises(ValueError, match="LQGSystem: m0 must have 4 entries"):
        LQGSystem(**{**p, "m0": np.zeros(3)})
    sol = exact_lqg(LQGSystem(**p), N=3)
    other = system(n_x=5)
    with pytest.raises(ValueError, match="simulate_exact_lqg: the solution's gains"):
        simulate_exact_lqg(sol, LQGSystem(**other), runs=2, rng=np.random.default_rng(0))


def test_measurement_floor():
    p = system()
    assert measurement_floor(p["C"], p["G"], p["H"], p["Sigma_w"]) == 0.0  # H Sigma_w H' > 0 with n_w > n_y
    H = np.zeros((2, 3))
    delta = measurement_floor(p["C"], p["G"], H, p["Sigma_w"], p["Sigma0"])
    top = np.linalg.eigvalsh(p["C"] @ (p["G"] @ p["Sigma_w"] @ p["G"].T + p["Sigma0"]) @ p["C"].T)[-1]
    assert delta == pytest.approx(1e-10 * top, rel=1e-12)
    # with the floor the noise-free-sensor problem is solvable; without it the filter breaks down
    q = {**p, "H": H, "Sigma_v": np.zeros((2, 2)), "Sigma0": np.zeros((4, 4))}
    with pytest.raises(NumericalError, match="innovation covariance"):
        exact_lqg(LQGSystem(**q), N=5)
    sol = exact_lqg(LQGSystem(**{**q, "Sigma_v": delta * np.eye(2)}), N=5)
    assert np.isfinite(sol.expected_cost)


def test_terminal_weight_of_a_degenerate_task_is_the_stabilizing_riccati_solution():
    """z = C1 x + D12 u with D12 square and invertible: the input cancels z, Q - S R^-1 S' = 0."""
    rng = np.random.default_rng(5)
    A = np.diag([1.6, 1.1, 0.5]) + 0.1 * np.triu(rng.standard_normal((3, 3)), 1)
    B = rng.standard_normal((3, 2))
    C1 = rng.standard_normal((2, 3))
    D12 = rng.standard_normal((2, 2))
    Q, R, S = C1.T @ C1, D12.T @ D12, C1.T @ D12
    tw = stabilizing_terminal_weight(A, B, Q, R, S)
    assert tw.degenerate and "degenerate task" in tw.reason and "\n" not in tw.reason
    Abar = A - B @ np.linalg.solve(R, S.T)
    assert len(tw.modes) == int(np.sum(np.abs(np.linalg.eigvals(Abar)) > 1))
    X = solve_discrete_are(A, B, Q, R, s=S)
    assert np.allclose(tw.Q_N, X, rtol=1e-10, atol=1e-12)
    K = np.linalg.solve(R + B.T @ X @ B, B.T @ X @ A + S.T)
    assert np.abs(np.linalg.eigvals(A - B @ K)).max() < 1
    # a state weight on the unstable modes makes the same task detectable: terminal weight 0
    ok = stabilizing_terminal_weight(A, B, Q + np.eye(3), R, S)
    assert not ok.degenerate and not ok.Q_N.any() and ok.reason == "detectable: terminal weight 0"
    # a singular R gets a floor on its null space only, and is said so
    R1 = np.diag([1.0, 0.0])
    f = stabilizing_terminal_weight(A, B, np.eye(3), R1, np.zeros((3, 2)))
    assert f.degenerate and "R is singular" in f.reason
    assert f.R[0, 0] == 1.0 and f.R[0, 1] == 0.0 and 0 < f.R[1, 1] < 1e-4


@pytest.mark.parametrize("observe_first", [True, False])
def test_the_loop_cost_of_the_exact_loop_is_its_expected_cost(observe_first):
    """loop_cost (the closed loop's second moments, soc's form of feedback) of the exact LQG's own
    loop with H = 0 (then F acts on what_{k|k} = 0) is the exact LQG's backward expected cost;
    without y_0 its first gain is 0 and the cost is higher; Monte Carlo agrees."""
    from soc_cli.numerics.control.exact_lqg import LinearLoop, loop_cost

    p = {**system(), "H": np.zeros((2, 3)), "m0": np.zeros(4)}   # soc's loop: deviations from the mean
    N = 80
    sol = exact_lqg(LQGSystem(**p), N=N, observe_first=observe_first)
    assert np.any(sol.Kx[0]) == observe_first
    A, B, C = (np.repeat(p[k][None], T, 0) for k, T in (("A", N), ("B", N), ("C", N + 1)))
    K = np.concatenate([sol.Kx, np.zeros((1, 4, 2))])
    got = loop_cost(LQGSystem(**p), LinearLoop(A, B, C, sol.L, K))
    assert abs(got.stage_cost - sol.stage_cost) <= 1e-9 * sol.stage_cost
    assert abs(sol.expected_cost - sol.stage_cost) <= 1e-9 * sol.expected_cost   # Q_N = 0
    cost, _, _ = simulate_exact_lqg(sol, LQGSystem(**p), runs=4000, rng=np.random.default_rng(5))
    assert abs(cost.mean() - got.stage_cost) <= 4 * cost.std(ddof=1) / np.sqrt(cost.size)
    if not observe_first:
        assert sol.stage_cost > exact_lqg(LQGSystem(**p), N=N).stage_cost


def test_the_loop_cost_sees_sensor_noise_shared_with_the_disturbance():
    """With H != 0 the exact LQG's u also acts on what (F); a soc-form loop with the same L, Kx
    but no F costs more, by loop_cost and by a Monte Carlo of that loop."""
    from soc_cli.numerics.control.exact_lqg import LinearLoop, loop_cost

    p = {**system(), "m0": np.zeros(4)}
    N = 60
    sol = exact_lqg(LQGSystem(**p), N=N)
    A, B, C = (np.repeat(p[k][None], T, 0) for k, T in (("A", N), ("B", N), ("C", N + 1)))
    K = np.concatenate([sol.Kx, np.zeros((1, 4, 2))])
    got = loop_cost(LQGSystem(**p), LinearLoop(A, B, C, sol.L, K))
    assert got.stage_cost > sol.stage_cost * (1 + 1e-6)
    no_F = dataclasses.replace(sol, F=np.zeros_like(sol.F), Kw=np.zeros_like(sol.Kw))
    cost, _, _ = simulate_exact_lqg(no_F, LQGSystem(**p), runs=4000, rng=np.random.default_rng(6))
    assert abs(cost.mean() - got.stage_cost) <= 4 * cost.std(ddof=1) / np.sqrt(cost.size)
