"""Replanning against exact linear-quadratic truth and the plain ROM-LQG."""

import numpy as np
import pytest

from soc_cli.numerics.control.controllers import LQGController
from soc_cli.numerics.cost import TaskCost
from soc_cli.numerics.control.lqg import kalman_gains, lqr_gains
from soc_cli.numerics.control.replan import ReplanController, ReplanOptions
from soc_cli.numerics.linear import ROM, Gains, Nominal, NoiseModel
from tests.numerics.runs import simulate_arrays as simulate
from tests.plugins.executor_models import RowwiseChain

N = 30


@pytest.fixture(scope="module")
def setup():
    """A linear chain whose 'ROM' is the chain itself, with a complete orthonormal POD basis."""
    m = RowwiseChain(n=6, n_u=2, n_y=2, decay=0.9, seed=4)
    u = np.full((N, m.n_u), 0.3)
    x = m.nominal(u)
    y = m.observe(x)
    cost = TaskCost.build(target=np.full(m.n_x, 2.0), N=N, dt=m.dt, hold_start=0.0, transient_weight=1.0,
                          hold_weight=1.0, control_weight=0.05, covariance_weight=0.0, band=None,
                          u_lower=None, u_upper=None)
    A = np.repeat(m.A[None], N, axis=0)
    B = np.repeat(m.B[None], N, axis=0)
    C = np.repeat(m.C[None], N + 1, axis=0)
    U = np.linalg.qr(np.random.default_rng(0).standard_normal((m.n_x, m.n_x)))[0]   # orthonormal, complete
    C_z = np.repeat(U.T[None], N + 1, axis=0)                                        # z = U' dx exactly
    Q = np.repeat((cost.weights[:-1, None, None] / m.n_x) * np.eye(m.n_x), 1, axis=0)
    L, S = lqr_gains(A, B, Q, cost.control_weight * np.eye(m.n_u), cost.weights[-1] / m.n_x * np.eye(m.n_x))
    W, V = 0.5 * np.eye(m.n_u), 1e-4 * np.eye(m.n_y)
    K, P = kalman_gains(A, B, C, W, V, np.zeros((m.n_x, m.n_x)))
    return dict(m=m, x=x, u=u, y=y, cost=cost, A=A, B=B, C=C, U=U, C_z=C_z, L=L, K=K, S=S, P=P, W=W, V=V)


def controller(s, **kw):
    rom = ROM(A=s["A"], B=s["B"], C=s["C"], C_z=s["C_z"], pod_basis=s["U"])
    gains = Gains(L=s["L"], K=s["K"], S=s["S"], P=s["P"])
    noise = NoiseModel(W=s["W"], V=s["V"], initial_var=np.zeros(s["m"].n_x))
    return ReplanController(s["m"], Nominal(u=s["u"], y=s["y"], x=s["x"]), rom, gains, noise, s["cost"], None,
                            ReplanOptions(**kw))


def run(s, ctl, runs=100, batch=100):
    m = s["m"]
    return simulate(m, ctl, s["x"], s["u"], s["y"], s["cost"], runs, 3, np.zeros(m.n_x), np.sqrt(s["W"]),
                    np.sqrt(s["V"]), batch)


def test_a_trigger_that_never_fires_is_the_rom_lqg(setup):
    s = setup
    plain = run(s, LQGController(s["A"], s["B"], s["C"], s["L"], s["K"]))
    never = run(s, controller(s, threshold=1e300))
    np.testing.assert_allclose(never.cost, plain.cost, rtol=1e-12)
    assert never.extras["replans"] == 0


def test_a_replan_solves_the_linear_quadratic_problem_from_the_estimate(setup):
    """On a linear model with an exact ROM, Gauss-Newton with block = 1 reaches the exact
    open-loop optimum from the estimated state: a least-squares problem solved here directly."""
    s = setup
    m, cost = s["m"], s["cost"]
    ctl = controller(s, block=1, iterations=1)
    ctl.reset(1)
    t = 12
    ctl.da_hat[0] = np.linspace(-0.5, 0.4, m.n_x)          # the estimate: x_hat = x_nom_t + da_hat
    ctl._replan(t, np.array([0]))
    x_hat = s["x"][t] + np.linspace(-0.5, 0.4, m.n_x)
    # Stacked prediction x_{t+i} = A^i x_hat + sum_j A^{i-1-j} B u_{t+j}, cost as least squares.
    steps = N - t
    rows, rhs = [], []
    for i in range(1, steps + 1):
        Gi = np.zeros((m.n_x, steps * m.n_u))
        for j in range(i):
            Gi[:, j * m.n_u:(j + 1) * m.n_u] = np.linalg.matrix_power(m.A, i - 1 - j) @ m.B
        wi = np.sqrt(cost.weights[t + i] / m.n_x)
        rows.append(wi * Gi)
        rhs.append(wi * (cost.target - np.linalg.matrix_power(m.A, i) @ x_hat))
    rows.append(np.sqrt(cost.control_weight) * np.eye(steps * m.n_u))
    rhs.append(np.zeros(steps * m.n_u))
    best = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0].reshape(steps, m.n_u)
    planned = s["u"][t:] + ctl.u_off[0, t:]
    np.testing.assert_allclose(planned, best, rtol=1e-7, atol=1e-9)
    assert ctl.count[0] == 1 and np.all(ctl.da_hat[0] == 0.0)


def test_replanning_lowers_the_cost_when_the_plan_misses_the_target(setup):
    """The shared nominal aims elsewhere (u = 0.3 does not reach 2.0); replans retarget it."""
    s = setup
    plain = run(s, LQGController(s["A"], s["B"], s["C"], s["L"], s["K"]))
    replan = run(s, controller(s, threshold=1e-3, max_replans=2, min_gap=5))
    assert 0 < replan.extras["replans"] <= 2 * 100
    assert replan.cost.mean() < 0.9 * plain.cost.mean()


def test_replans_do_not_depend_on_the_batch(setup):
    s = setup
    a = run(s, controller(s, trigger="innovation", threshold=0.3, min_gap=4), runs=100, batch=100)
    b = run(s, controller(s, trigger="innovation", threshold=0.3, min_gap=4), runs=100, batch=50)
    assert a.extras["replans"] > 0
    np.testing.assert_array_equal(a.cost, b.cost)
    assert a.extras["replans"] == b.extras["replans"]


def test_a_replan_costs_the_same_alone_or_in_a_batch(setup):
    """Runs replanned together get the plans and spend the model steps they do one at a time: a
    run whose line search failed stops iterating (its next step would be the same one, failing
    again), however long the others go on."""
    s = setup
    m, R, t = s["m"], 12, 1
    da = np.random.default_rng(3).standard_normal((R, m.n_x))
    together = controller(s, iterations=5)
    together.reset(R)
    together.da_hat[:] = da
    together._replan(t, np.arange(R))
    steps = 0
    for i in range(R):
        alone = controller(s, iterations=5)
        alone.reset(R)
        alone.da_hat[:] = da
        alone._replan(t, np.array([i]))
        for name in ("u_off", "y_off", "z_off", "rest"):
            np.testing.assert_array_equal(getattr(alone, name)[i], getattr(together, name)[i])
        steps += alone.model_steps
    assert together.model_steps == steps


def test_replan_model_steps_do_not_depend_on_the_batch(setup):
    s = setup
    kw = dict(threshold=1e-3, max_replans=2, min_gap=5)
    a = run(s, controller(s, **kw), runs=100, batch=100)
    b = run(s, controller(s, **kw), runs=100, batch=50)
    np.testing.assert_array_equal(a.cost, b.cost)
    assert a.extras["replan_model_steps"] == b.extras["replan_model_steps"] > 0


class _Forgetful(dict):
    """A cache that never keeps anything."""

    def __setitem__(self, key, value):
        pass


def test_the_cache_holds_only_the_inverses_and_rebuilding_them_changes_no_bit(setup):
    s = setup
    kw = dict(threshold=1e-3, max_replans=2, min_gap=5)
    cached = controller(s, **kw)
    a = run(s, cached, runs=100, batch=50)
    assert cached._hessians
    for t, H_inv in cached._hessians.items():
        P = -(-(N - t) // cached.block) * s["m"].n_u
        assert isinstance(H_inv, np.ndarray) and H_inv.shape == (P, P)
    rebuilt = controller(s, **kw)
    rebuilt._hessians = _Forgetful()
    b = run(s, rebuilt, runs=100, batch=50)
    np.testing.assert_array_equal(a.cost, b.cost)
    np.testing.assert_array_equal(a.error_mean, b.error_mean)


def test_the_innovation_trigger_waits_for_a_full_window(setup):
    """With threshold 1 the test fires whenever it may: first at t = min_gap, its window full."""
    s = setup
    ctl = controller(s, trigger="innovation", threshold=1.0, max_replans=1, min_gap=4)
    run(s, ctl, runs=50, batch=50)
    np.testing.assert_array_equal(ctl.last, 4)
    assert np.all(ctl.count == 1)


def test_a_controller_declares_what_it_needs_from_the_rom(setup):
    """replan's spec names the ROM's performance outputs (the evaluate stage refuses a config that
    does not identify them); its constructor refuses a ROM without them; an unknown need is refused."""
    from soc_cli.numerics.control.controllers import CONTROLLERS, ControllerSpec

    assert set(CONTROLLERS["replan"].needs) == {"performance_outputs"}
    assert not CONTROLLERS["closed_loop"].needs and not CONTROLLERS["mpc"].needs
    s = setup
    with pytest.raises(ValueError, match="needs a ROM with performance outputs"):
        ReplanController(s["m"], Nominal(u=s["u"], y=s["y"], x=s["x"]), ROM(A=s["A"], B=s["B"], C=s["C"]),
                         Gains(L=s["L"], K=s["K"], S=s["S"], P=s["P"]),
                         NoiseModel(W=s["W"], V=s["V"], initial_var=np.zeros(s["m"].n_x)), s["cost"], None)
    with pytest.raises(ValueError, match=r"needs \['sensor_model'\]"):
        ControllerSpec(lambda inp: None, "x", "x", needs={"sensor_model": "why"})


def _general_cost(m, rate=True):
    """The task with a per-state weight, a control matrix and reference and a rate weight."""
    q = np.linspace(0.2, 2.0, m.n_x)
    R = np.array([[0.08, 0.02], [0.02, 0.05]])
    return TaskCost.build(target=np.full(m.n_x, 2.0), N=N, dt=m.dt, hold_start=0.0, transient_weight=1.0,
                          hold_weight=1.0, control_weight=R, covariance_weight=0.0, band=None,
                          u_lower=None, u_upper=None, state_weight=q, control_reference=np.array([0.1, -0.2]),
                          rate_weight=np.array([[0.3, 0.0], [0.0, 0.6]]) if rate else None)


@pytest.mark.parametrize("rate", [True, False])
def test_a_replan_solves_the_general_task_from_the_estimate(setup, rate):
    """The general task (per-state weight q, control matrix R and reference u_ref, rate weight
    R_d with the command applied before the replan): one Gauss-Newton step with block = 1 on the
    linear chain reaches the exact optimum, a least-squares problem stacked here directly."""
    s = setup
    m = s["m"]
    cost = _general_cost(m, rate)
    rom = ROM(A=s["A"], B=s["B"], C=s["C"], C_z=s["C_z"], pod_basis=s["U"])
    gains = Gains(L=s["L"], K=s["K"], S=s["S"], P=s["P"])
    noise = NoiseModel(W=s["W"], V=s["V"], initial_var=np.zeros(m.n_x))
    ctl = ReplanController(m, Nominal(u=s["u"], y=s["y"], x=s["x"]), rom, gains, noise, cost, None,
                           ReplanOptions(block=1, iterations=1))
    ctl.reset(1)
    t = 12
    ctl.da_hat[0] = np.linspace(-0.5, 0.4, m.n_x)
    u_prev = np.array([0.7, -0.1])                      # the command applied at t - 1
    ctl.u_applied[0] = u_prev
    ctl._replan(t, np.array([0]))
    x_hat = s["x"][t] + np.linspace(-0.5, 0.4, m.n_x)
    steps, n_u = N - t, m.n_u

    def root(M):
        w, V = np.linalg.eigh(M)
        return (V * np.sqrt(w)) @ V.T

    rows, rhs = [], []
    for i in range(1, steps + 1):
        Gi = np.zeros((m.n_x, steps * n_u))
        for j in range(i):
            Gi[:, j * n_u:(j + 1) * n_u] = np.linalg.matrix_power(m.A, i - 1 - j) @ m.B
        wi = np.sqrt(cost.weights[t + i] / m.n_x * cost.state_weight)[:, None]
        rows.append(wi * Gi)
        rhs.append(wi[:, 0] * (cost.target - np.linalg.matrix_power(m.A, i) @ x_hat))
    Rh = root(cost.control_matrix)
    rows.append(np.kron(np.eye(steps), Rh))
    rhs.append(np.tile(Rh @ cost.control_reference, steps))
    if rate:
        Dh = root(cost.rate_weight)
        D = np.kron(np.eye(steps), np.eye(n_u)) - np.kron(np.eye(steps, k=-1), np.eye(n_u))
        rows.append(np.kron(np.eye(steps), Dh) @ D)
        rhs.append(np.concatenate([Dh @ u_prev, np.zeros((steps - 1) * n_u)]))
    best = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0].reshape(steps, n_u)
    planned = s["u"][t:] + ctl.u_off[0, t:]
    np.testing.assert_allclose(planned, best, rtol=1e-7, atol=1e-9)
    # the cost trigger's scale is the new plan's remaining task cost (its rate term included)
    X, J = ctl._rollout(x_hat[None], planned[None], t, u_prev[None])
    assert ctl.rest[0, t] == pytest.approx(J[0], rel=1e-12)


def test_replan_feeds_back_the_move_applied_last_with_rate_gains(setup):
    """Gains with L_u (the design's rate weight): the feedback adds -L_u,k du_{k-1}, the last
    move's deviation from the run's own plan."""
    s = setup
    m = s["m"]
    rom = ROM(A=s["A"], B=s["B"], C=s["C"], C_z=s["C_z"], pod_basis=s["U"])
    L_u = np.random.default_rng(2).standard_normal((N, m.n_u, m.n_u))
    L_u[0] = 0.0
    gains = Gains(L=s["L"], K=s["K"], S=s["S"], P=s["P"], L_u=L_u, S_u=np.zeros((N + 1, m.n_x + m.n_u, m.n_u)),
                  R_d=np.eye(m.n_u))
    noise = NoiseModel(W=s["W"], V=s["V"], initial_var=np.zeros(m.n_x))
    ctl = ReplanController(m, Nominal(u=s["u"], y=s["y"], x=s["x"]), rom, gains, noise, _general_cost(m), None,
                           ReplanOptions(threshold=1e300))
    ctl.reset(3)
    du = np.array([[0.1, -0.2], [0.0, 0.3], [1.0, 1.0]])
    ctl.update(0, du, np.zeros((3, m.n_y)))
    want = -ctl.da_hat @ s["L"][1].T - du @ L_u[1].T
    np.testing.assert_allclose(ctl.control(1), want, rtol=0, atol=1e-12)
