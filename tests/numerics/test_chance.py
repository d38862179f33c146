"""The chance-constraint prediction (numerics/control/chance.py) against a brute-force Monte Carlo
on the true model, and the rounds' search and stopping logic on made-up predictions."""

import numpy as np
import pytest

from soc_cli.numerics.control.chance import (Prediction, RoundRecord, best_round, meets, predict, propose, required, reshape,
                                             shift_fractions)
from soc_cli.numerics.control.controllers import LQGController
from soc_cli.numerics.control.lqg import kalman_gains, lqr_gains
from soc_cli.numerics.cost import TaskCost
from soc_cli.numerics.linear import ROM, Nominal, NoiseModel
from soc_cli.numerics.simulation.montecarlo import RunPlan, simulate
from tests.plugins.linear import LinearChain

N = 40
RUNS = 4000


def _setup(u_level=0.05):
    m = LinearChain(n=6, n_u=2, n_y=2, decay=0.85, seed=3)
    u = np.full((N, m.n_u), u_level)
    x = m.nominal(u)
    nom = Nominal(u=u, y=m.observe(x), x=x)
    A = np.repeat(m.A[None], N, axis=0)
    B = np.repeat(m.B[None], N, axis=0)
    C = np.repeat(m.C[None], N + 1, axis=0)
    # the exact model as its own "ROM": performance outputs z = x (U = I), so the field is exact
    eye = np.eye(m.n_x)
    rom = ROM(A=A, B=B, C=C, C_z=np.repeat(eye[None], N + 1, axis=0), pod_basis=eye)
    noise = NoiseModel(W=0.05 * np.eye(m.n_u), V=0.05 * np.eye(m.n_y), initial_var=np.zeros(m.n_x))
    L, _ = lqr_gains(A, B, np.eye(m.n_x), 0.05 * np.eye(m.n_u), np.eye(m.n_x))
    K, _ = kalman_gains(A, B, C, noise.W, noise.V, np.zeros((m.n_x, m.n_x)))
    cost = TaskCost.build(target=x[-1], N=N, dt=m.dt, hold_start=3.0, transient_weight=0.1, hold_weight=1.0,
                          control_weight=0.01, covariance_weight=0.0, band=0.75,
                          u_lower=np.zeros(m.n_u), u_upper=np.full(m.n_u, 5.0))
    return m, nom, rom, noise, LQGController(A, B, C, L, K), cost


def test_prediction_matches_brute_force_monte_carlo_with_clipping():
    m, nom, rom, noise, ctl, cost = _setup()
    bounds = (cost.u_lower, cost.u_upper)
    pred = predict(rom, ctl, nom, cost, noise, bounds, RUNS, seed=7)
    st = simulate(m, ctl, nom, cost, noise, RunPlan(RUNS, 11, 1000, bounds))
    p_mc = float(st.in_band.mean())
    se = np.sqrt(2 * p_mc * (1 - p_mc) / RUNS)
    assert 0.3 < p_mc < 0.95 and st.saturated_fraction > 0.1        # the case exercises clipping
    assert abs(pred.in_band_fraction - p_mc) < 3 * se
    assert abs(pred.saturated_fraction - st.saturated_fraction) < 0.01
    assert abs(pred.expected_cost - st.cost.mean()) < 4 * st.cost.std() / np.sqrt(RUNS / 2)
    # clipping biases the loop (positive noise cannot be cancelled): the prediction sees it
    hold = cost.hold
    assert np.abs(pred.mean_error[hold] - st.error_mean[hold].mean(axis=1)).max() < 0.01
    assert np.abs(st.error_mean[hold]).max() > 0.03
    # per state, the mean of x - target over the runs and the hold (the per-state offsets read it)
    truth = (st.error_mean[hold] + nom.x[hold] - cost.target).mean(axis=0)
    assert np.abs(pred.hold_bias - truth).max() < 0.01
    assert np.ptp(truth) > 0.05                  # the bias is not the same on every state
    # and a prediction without the clipping would be wrong: the test can fail
    free = predict(rom, ctl, nom, cost, noise, None, RUNS, seed=7)
    assert abs(free.in_band_fraction - p_mc) > 3 * se


def test_prediction_is_deterministic_and_refuses_a_rom_without_the_field():
    m, nom, rom, noise, ctl, cost = _setup()
    a = predict(rom, ctl, nom, cost, noise, None, 1500, seed=(0, 21))
    b = predict(rom, ctl, nom, cost, noise, None, 1500, seed=(0, 21))
    assert np.array_equal(a.cost, b.cost) and np.array_equal(a.hot, b.hot)
    bare = ROM(A=rom.A, B=rom.B, C=rom.C)
    with pytest.raises(ValueError, match="performance outputs"):
        predict(bare, ctl, nom, cost, noise, None, 10, seed=0)


def _pred(hot, cold, band=1.0):
    hot, cold = np.asarray(hot, float), np.asarray(cold, float)
    return Prediction(np.zeros(hot.size), hot, cold, band, 0.0, np.zeros(3))


def test_shift_fractions_count_the_runs_in_band_after_a_shift():
    rng = np.random.default_rng(0)
    hot = rng.normal(0.5, 0.4, 500)
    cold = hot - rng.uniform(0.2, 1.5, 500)
    pred = _pred(hot, cold)
    shifts = np.linspace(-1, 1, 41)
    direct = [np.mean((hot + d <= 1.0) & (cold + d >= -1.0)) for d in shifts]
    assert np.allclose(shift_fractions(pred, shifts), direct)
    assert shift_fractions(pred, np.array([0.0]))[0] == pred.in_band_fraction


def test_best_round_least_cost_among_those_that_meet_else_highest_share():
    rounds = [RoundRecord(0.0, 0.90, 158.0, False), RoundRecord(-0.3, 0.96, 162.0, True),
              RoundRecord(-0.2, 0.951, 159.0, True)]
    assert best_round(rounds) == 2
    missing = [RoundRecord(0.0, 0.90, 158.0, False), RoundRecord(-0.3, 0.93, 162.0, False),
               RoundRecord(-0.2, 0.93, 160.0, False)]
    assert best_round(missing) == 2


def test_propose_stops_at_once_when_round_zero_meets():
    pred = _pred(np.full(100, 0.5), np.full(100, -0.5))
    assert propose([RoundRecord(0.0, 1.0, 1.0, True)], pred, 0.95, 0.01) is None


def test_propose_moves_the_plan_away_from_the_hot_tail():
    # 10 % of runs leave hot by up to 0.2: a cold shift of 0.2 brings them in
    hot = np.r_[np.full(90, 0.5), np.linspace(1.02, 1.2, 10)]
    pred = _pred(hot, np.full(100, -0.5))
    nxt = propose([RoundRecord(0.0, 0.90, 10.0, False)], pred, 0.95, 0.01)
    assert np.isclose(nxt, -0.1, atol=0.002)   # the 5 runs nearest the band come in at -0.1


def test_propose_bisects_inside_the_bracket_and_stops_when_it_is_narrow():
    pred = _pred(np.full(100, 0.2), np.full(100, -0.2))   # every shift in [-0.8, 0.8] is in band
    rounds = [RoundRecord(0.0, 0.90, 10.0, False), RoundRecord(-0.3, 0.97, 11.0, True)]
    # the shift model says 0 would do, but round 0 missed there: the midpoint of (0, -0.3)
    assert np.isclose(propose(rounds, pred, 0.95, 0.01), -0.15)
    rounds.append(RoundRecord(-0.15, 0.94, 10.5, False))
    assert np.isclose(propose(rounds, pred, 0.95, 0.01), -0.225)
    narrow = [RoundRecord(0.0, 0.90, 10.0, False), RoundRecord(-0.105, 0.96, 11.0, True),
              RoundRecord(-0.1, 0.94, 10.5, False)]
    assert propose(narrow, pred, 0.95, 0.01) is None


def test_propose_stops_when_the_prediction_stops_improving():
    hot = np.r_[np.full(80, 0.5), np.full(20, 2.5)]   # 20 % far out of band: out of reach
    pred = _pred(hot, np.full(100, 2.5 - 3.0))
    rounds = [RoundRecord(0.0, 0.80, 10.0, False), RoundRecord(-0.5, 0.80, 12.0, False)]
    assert propose(rounds, pred, 0.95, 0.01) is None
    # a round that misses but almost reaches steps on by tol at least, and never repeats itself
    near = _pred(np.r_[np.full(90, 0.5), np.full(10, 1.001)], np.full(100, -0.5))
    nxt = propose([RoundRecord(0.0, 0.94, 10.0, False), RoundRecord(-0.2, 0.949, 10.5, False)], near, 0.95, 0.01)
    assert nxt is not None and nxt <= -0.21 + 1e-12


def test_the_margin_is_a_one_sided_binomial_test_of_z_standard_errors():
    # A ROM closed loop whose true share is exactly p passes the margin of z standard errors in
    # ~Phi(-z) of predictions (scipy's binomial tail, not the normal approximation it is built from).
    from scipy.stats import binom, norm

    for p, n in [(0.95, 4000), (0.9, 4000), (0.95, 1000), (0.8, 2000)]:
        for z in (1.0, 1.645):
            need = required(p, n, z)
            k = int(np.ceil(need * n - 1e-9))            # the fewest in-band runs that meet
            false_pass = binom.sf(k - 1, n, p)
            assert abs(false_pass - norm.sf(z)) < 0.025, (p, n, z, false_pass)
            assert meets(k / n, p, n, z) and not meets((k - 1) / n, p, n, z)
    # and a share at p itself no longer meets; without the runs there is no margin
    assert not meets(0.95, 0.95, 4000, z=1.0) and meets(0.95, 0.95)
    assert required(0.95, 16000, z=1.0) == pytest.approx(0.95 + np.sqrt(0.95 * 0.05 / 16000))
    assert required(0.95, None) == 0.95 and required(0.95, 4000, z=0.0) == 0.95
    with pytest.raises(ValueError, match="runs"):
        required(0.95, 0)


def test_reshape_moves_each_state_against_its_bias_less_the_mean():
    bias = np.array([0.3, -0.1, 0.0, 0.2])
    pred = Prediction(np.zeros(2), np.zeros(2), np.zeros(2), 1.0, 0.0, np.zeros(3), bias)
    first = reshape(None, pred)
    assert np.allclose(first, [-0.2, 0.2, 0.1, -0.1]) and abs(first.sum()) < 1e-12
    assert np.allclose(reshape(first, pred), 2 * first)
    flat = Prediction(np.zeros(2), np.zeros(2), np.zeros(2), 1.0, 0.0, np.zeros(3), np.full(4, 0.7))
    assert np.allclose(reshape(first, flat), first)       # a uniform bias is the offset's, not the shape's
    with pytest.raises(ValueError, match="hold_bias"):
        reshape(None, _pred([0.0], [0.0]))
