"""Disturbance channels (a model's n_w and step(x, u, k, w)): the impulse experiments in w give
the exact Markov parameters C A^(k-j-1) G of a known linear system, TV-ERA realizes [B | B_w]
with one A, C, the oracle's finite differences give G, the Monte Carlo and the EnKF pass w to
step (not to u) with the exact moments of x_{k+1} = A x_k + G w_k, and the Kalman recursion with
B_w is the exact one."""

import numpy as np
import pytest

from soc_cli.errors import ModelError
from soc_cli.models import CheckedModel
from soc_cli.numerics.control.controllers import OpenLoop
from soc_cli.numerics.control.lqg import kalman_gains
from soc_cli.numerics.identification.markov import impulse_experiments
from soc_cli.numerics.identification.tvera import markov_rel_error, tvera
from soc_cli.numerics.linear import Nominal, NoiseModel, rom_markov
from soc_cli.numerics.planning import enkf
from soc_cli.numerics.simulation.linearize import jacobians
from soc_cli.numerics.simulation.montecarlo import RunPlan, simulate
from soc_cli.numerics.cost import TaskCost
from tests.plugins.disturbed import DisturbedChain
from tests.plugins.linear import LinearChain

N, P, Q = 30, 4, 4


def _exact(chain, K, G):
    h = np.zeros((K + 1, N, chain.n_y, G.shape[1]))
    for k in range(K + 1):
        for j in range(min(k, N)):
            h[k, j] = chain.C @ np.linalg.matrix_power(chain.A, k - j - 1) @ G
    return h


@pytest.mark.parametrize("central", [False, True])
@pytest.mark.parametrize("rollouts", [10**6, 7])
def test_impulses_in_w_give_the_disturbance_markov_parameters(central, rollouts):
    chain = DisturbedChain(n=6, n_u=2, n_y=2, n_w=3)
    u = np.random.default_rng(0).uniform(-1, 1, (N, 2))
    K = N + P - 1
    exp = impulse_experiments(CheckedModel(chain, "chain"), chain.x0, u, 0.01, K, central=central,
                              max_rollouts=rollouts)
    assert exp.markov.shape == (K + 1, N, 2, 5)
    np.testing.assert_allclose(exp.markov[..., :2], _exact(chain, K, chain.B), rtol=0, atol=1e-10)
    np.testing.assert_allclose(exp.markov[..., 2:], _exact(chain, K, chain.G), rtol=0, atol=1e-10)
    # the inputs' columns are the bits of the experiments without w
    plain = impulse_experiments(CheckedModel(LinearChain(n=6, n_u=2, n_y=2), "plain"), chain.x0, u, 0.01, K,
                                central=central, max_rollouts=rollouts)
    np.testing.assert_allclose(exp.markov[..., :2], plain.markov, rtol=0, atol=1e-13)


def test_tvera_realizes_b_and_b_w_with_one_a_and_c():
    chain = DisturbedChain(n=6, n_u=2, n_y=2, n_w=3)
    u = np.zeros((N, 2))
    K = N + P - 1
    exp = impulse_experiments(CheckedModel(chain, "chain"), chain.x0, u, 0.01, K)
    rz = tvera(exp.markov, N, P, Q, rank_tol=1e-9)
    B, B_w = rz.B[:, :, :2], rz.B[:, :, 2:]
    assert markov_rel_error(rom_markov(rz.A, B_w, rz.C), _exact(chain, N, chain.G), N) < 1e-8
    assert markov_rel_error(rom_markov(rz.A, B, rz.C), _exact(chain, N, chain.B), N) < 1e-8


def test_the_oracles_finite_differences_give_g():
    chain = DisturbedChain(n=5, n_u=2, n_y=2, n_w=3)
    x = np.tile(chain.x0, (4, 1))
    u = np.zeros((3, 2))
    A, B, B_w, C, steps = jacobians(CheckedModel(chain, "chain"), x, u, n_w=3)
    np.testing.assert_allclose(A, np.broadcast_to(chain.A, A.shape), atol=1e-8)
    np.testing.assert_allclose(B, np.broadcast_to(chain.B, B.shape), atol=1e-8)
    np.testing.assert_allclose(B_w, np.broadcast_to(chain.G, B_w.shape), atol=1e-8)
    assert steps == 3 * 2 * (5 + 2 + 3)


def test_checked_model_passes_w_and_refuses_what_does_not_fit():
    chain = DisturbedChain(n=4, n_u=1, n_y=1, n_w=2)
    m = CheckedModel(chain, "chain")
    assert m.n_w == 2
    x, u = np.zeros((3, 4)), np.zeros((3, 1))
    w = np.ones((3, 2))
    np.testing.assert_array_equal(m.step(x, u, 0, w), w @ chain.G.T)
    np.testing.assert_array_equal(m.step(x, u, 0), np.zeros((3, 4)))       # w = None: no disturbance
    with pytest.raises(ModelError, match=r"step expects w \(B, 2\), got \(3, 1\)"):
        m.step(x, u, 0, np.ones((3, 1)))
    with pytest.raises(ModelError, match="declares no n_w"):
        CheckedModel(LinearChain(n=4, n_u=1, n_y=1), "plain").step(x, u, 0, w)
    chain.n_w = 0
    with pytest.raises(ModelError, match="optional attribute n_w must be a positive integer"):
        CheckedModel(chain, "chain")


def _moments_case(n_w=2):
    chain = DisturbedChain(n=4, n_u=1, n_y=1, n_w=n_w)
    model = CheckedModel(chain, "chain")
    Nk = 12
    u = np.zeros((Nk, 1))
    x = chain.nominal(u)
    y = x @ chain.C.T
    W = np.diag([0.5, 2.0][:n_w])
    noise = NoiseModel(W=W, V=np.eye(1), initial_var=np.zeros(4), disturbance=True)
    cost = TaskCost.build(target=np.zeros(4), N=Nk, dt=chain.dt, hold_start=0.0, transient_weight=1.0,
                          hold_weight=1.0, control_weight=0.0, covariance_weight=0.0, band=None,
                          u_lower=None, u_upper=None)
    return chain, model, Nk, Nominal(u=u, y=y, x=x), noise, cost, W


def test_monte_carlo_gives_the_exact_moments_of_the_disturbed_chain():
    chain, model, Nk, nominal, noise, cost, W = _moments_case()
    st = simulate(model, OpenLoop(1), nominal, cost, noise, RunPlan(runs=4000, seed=3, batch=1000))
    Sigma = np.zeros((4, 4))
    for k in range(Nk):
        Sigma = chain.A @ Sigma @ chain.A.T + chain.G @ W @ chain.G.T
    std = np.sqrt(np.diag(Sigma))
    # sample standard deviations of 4000 runs: within 5 % (about 4.5 standard errors)
    np.testing.assert_allclose(st.error_std[-1], std, rtol=0.05)
    assert chain.calls_with_w > 0 and not np.any(st.control_mean)   # w went to step, not to u


def test_the_enkf_forecast_spread_follows_g_w_g():
    chain, model, Nk, nominal, noise, cost, W = _moments_case()
    m = 4000
    rng = np.random.default_rng(0)
    ens = enkf.draw_noise(rng, m, 1, np.zeros(4), np.sqrt(W), np.eye(1) * 1e3, disturbance=True)
    assert ens.w.shape == (1, m, 2)
    res = enkf.propagate(model, np.zeros((1, 1, 1)), chain.x0, ens, lambda k, mu, tr: tr, lambda u: 0 * u[:, 0],
                         keep_first=True)
    # one step from a point: Sigma_1 = G W G' (the analysis with V = 1e6 barely moves it)
    exact = np.sqrt(np.diag(chain.G @ W @ chain.G.T))
    np.testing.assert_allclose(res.std[1], exact, rtol=0.06)
    np.testing.assert_array_equal(res.x[1], chain.x0 @ chain.A.T)    # the nominal row had w = 0


def test_kalman_gains_with_b_w_is_the_exact_filter_of_the_disturbed_chain():
    chain = DisturbedChain(n=4, n_u=1, n_y=1, n_w=2)
    Nk = 8
    A = np.broadcast_to(chain.A, (Nk, 4, 4)).copy()
    G = np.broadcast_to(chain.G, (Nk, 4, 2)).copy()
    C = np.broadcast_to(chain.C, (Nk + 1, 1, 4)).copy()
    W, V = np.diag([0.5, 2.0]), np.eye(1)
    K, P = kalman_gains(A, G, C, W, V, np.zeros((4, 4)))
    Pk = np.zeros((4, 4))     # the textbook recursion, written out here
    for k in range(Nk):
        Pm = chain.A @ Pk @ chain.A.T + chain.G @ W @ chain.G.T
        Kk = Pm @ chain.C.T @ np.linalg.inv(chain.C @ Pm @ chain.C.T + V)
        Pk = (np.eye(4) - Kk @ chain.C) @ Pm
        np.testing.assert_allclose(K[k + 1], Kk, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(P[k + 1], Pk, rtol=1e-10, atol=1e-12)
