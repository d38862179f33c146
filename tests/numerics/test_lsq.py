"""Least-squares Markov parameters from random-input experiments (numerics/identification/lsq.py),
against known linear systems and an explicit least-squares solve."""

import dataclasses

import numpy as np
import pytest

from soc_cli.models.checked import CheckedModel
from soc_cli.numerics.identification.lsq import BLOCK, ExperimentDesign, Moments, markov_lsq, random_experiments
from soc_cli.numerics.identification.tvera import hankel, noise_floor, tvera
from tests.plugins.linear import LinearChain


def exact_markov(A, B, C, K, N):
    """h_{k,j} = C A^{k-1-j} B for j < k, (K+1, N, n_y, n_u)."""
    h = np.zeros((K + 1, N, C.shape[0], B.shape[1]))
    powers = [np.eye(A.shape[0])]
    for _ in range(K):
        powers.append(A @ powers[-1])
    for k in range(K + 1):
        for j in range(min(k, N)):
            h[k, j] = C @ powers[k - 1 - j] @ B
    return h


def window_mask(K, N, L):
    lag = np.arange(K + 1)[:, None] - np.arange(N)[None, :] - 1
    return (lag >= 0) & (lag <= L)


class Modes:
    """x_{k+1} = A x_k + B u_k, y = C x: three controllable and observable modes (0.8, -0.6, 0.4)
    and three more the sensors never see, so the minimal order is 3 (n_x = 6)."""

    n_x, n_u, n_y, dt = 6, 2, 2, 0.1

    def __init__(self):
        rng = np.random.default_rng(5)
        self.A = np.diag([0.8, -0.6, 0.4, 0.9, 0.5, 0.2])
        self.B = rng.standard_normal((6, 2))
        self.C = np.hstack([rng.standard_normal((2, 3)), np.zeros((2, 3))])

    def initial_state(self):
        return np.ones(6)

    def step(self, x, u, k):
        return x @ self.A.T + u @ self.B.T

    def observe(self, x):
        return x @ self.C.T


class SeededNoisy(LinearChain):
    """A stochastic model: its own process noise, drawn from (seed of the rollout, k)."""

    stochastic = True

    def step(self, x, u, k, seeds=None):
        noise = np.stack([np.random.default_rng([int(s), k]).standard_normal(self.n_x) for s in seeds])
        return x @ self.A.T + u @ self.B.T + 0.01 * noise


def test_moments_solve_equals_an_explicit_least_squares_with_intercept():
    rng = np.random.default_rng(0)
    M, T, n_u, n_y, L = 90, 6, 2, 3, 2
    du = rng.standard_normal((M, T, n_u))
    dy = rng.standard_normal((M, T + 1, n_y))
    m = Moments(T, T, n_u, n_y, L)
    m.add(du[:40], dy[:40])
    m.add(du[40:], dy[40:])
    fit = markov_lsq(m)
    for k in range(1, T + 1):
        js = [k - 1 - lag for lag in range(min(L, k - 1) + 1)]
        Phi = np.hstack([np.ones((M, 1))] + [du[:, j] for j in js])
        theta, *_ = np.linalg.lstsq(Phi, dy[:, k], rcond=None)
        resid = dy[:, k] - Phi @ theta
        dof = M - Phi.shape[1]
        cov_diag = np.diag(np.linalg.inv(Phi.T @ Phi))[1:]
        for a, j in enumerate(js):
            np.testing.assert_allclose(fit.markov[k, j], theta[1 + a * n_u:1 + (a + 1) * n_u].T, rtol=1e-10, atol=1e-12)
            want = np.sqrt(cov_diag[a * n_u:(a + 1) * n_u][None, :] * (resid ** 2).sum(0)[:, None] / dof)
            np.testing.assert_allclose(fit.markov_std[k, j], want, rtol=1e-8)
        # outside the window: nothing estimated
        assert not fit.markov[k, :max(0, k - 1 - L)].any()


def test_noise_free_random_experiments_recover_the_exact_markov_parameters():
    lin = LinearChain(n=4, decay=0.5)
    N, K = 12, 14
    mom, _, steps = random_experiments(CheckedModel(lin, "lin"), lin.x0, np.zeros((N, 2)),
                                       ExperimentDesign(0.1, K, K - 1, seed=1), 128)
    fit = markov_lsq(mom)
    h = exact_markov(lin.A, lin.B, lin.C, K, N)
    assert np.abs(fit.markov - h).max() < 1e-10 * np.abs(h).max()
    assert steps == 128 * K + K           # the experiments and the nominal, K steps each


def test_least_squares_error_falls_like_one_over_sqrt_M_and_the_standard_errors_are_calibrated():
    lin = LinearChain(n=4, decay=0.5)
    model = CheckedModel(lin, "lin")
    N, L = 15, 10
    K = N + 3
    h = exact_markov(lin.A, lin.B, lin.C, K, N)
    mask = window_mask(K, N, L)
    Ms = np.unique(np.round(np.logspace(2, 4, 5)).astype(int))       # 100 .. 10000: two decades
    errors = []
    for M in Ms:
        design = ExperimentDesign(0.2, K, L, seed=7, W_sqrt=0.1 * np.eye(2), V_sqrt=0.1 * np.eye(2))
        mom, _, _ = random_experiments(model, lin.x0, np.zeros((N, 2)), design, int(M))
        fit = markov_lsq(mom)
        e = (fit.markov - h)[mask]
        errors.append(np.linalg.norm(e))
        z = e / fit.markov_std[mask]
        assert 0.85 < np.sqrt(np.mean(z ** 2)) < 1.15, M       # standard errors are what the errors are
        assert np.mean(np.abs(z) > 3) < 0.01
    slope = np.polyfit(np.log(Ms), np.log(errors), 1)[0]
    assert -0.6 <= slope <= -0.4, (slope, errors)


def test_the_noise_floor_keeps_the_true_order_when_the_noise_allows_it():
    sys_ = Modes()
    model = CheckedModel(sys_, "modes")
    N, p, q = 20, 4, 4
    K = N + p - 1
    L = p + q + 6
    exact = exact_markov(sys_.A, sys_.B, sys_.C, K, N)
    s_true = np.linalg.svd(hankel(exact, 10, p, q), compute_uv=False)
    assert s_true[2] > 1e-3 * s_true[0] and s_true[3] < 1e-12 * s_true[0]   # minimal order 3
    orders = {}
    for M in (192, 19200):
        design = ExperimentDesign(0.5, K, L, seed=2, W_sqrt=0.05 * np.eye(2), V_sqrt=0.2 * np.eye(2))
        mom, _, _ = random_experiments(model, sys_.initial_state(), np.zeros((N, 2)), design, M)
        fit = markov_lsq(mom)
        floor = noise_floor(fit.markov_std, N, p, q)
        rz = tvera(fit.markov, N, p, q, floor=floor)
        orders[M] = rz.order
        # without the floor the noise fills every Hankel direction
        assert tvera(fit.markov, N, p, q).order[p + 1:].min() == min(p * 2, q * 2)
        # the floor lies above every singular value the noise alone makes (the exact ones removed)
        noise_only = np.linalg.svd(hankel(fit.markov - exact, 10, p, q), compute_uv=False)
        assert noise_only[0] < floor[10]
    assert orders[192].max() <= 3                    # noisy: never more than the true order
    assert (orders[19200][q:] == 3).all()            # enough experiments: the true order wherever
    #                                                  q block columns of inputs exist


def test_results_do_not_depend_on_batches_tasks_or_a_pilot():
    lin = LinearChain(n=4, decay=0.5)
    model = CheckedModel(lin, "lin")
    N, K, L = 10, 12, 6
    design = ExperimentDesign(0.1, K, L, seed=4, V_sqrt=0.1 * np.eye(2))
    run = lambda M, d=design, **kw: random_experiments(model, lin.x0, np.zeros((N, 2)), d, M, **kw)  # noqa: E731
    whole = markov_lsq(run(3 * BLOCK + 10)[0])
    small = markov_lsq(run(3 * BLOCK + 10, dataclasses.replace(design, max_rollouts=BLOCK + 5))[0])
    pilot, _, _ = run(2 * BLOCK)
    resumed = markov_lsq(run(3 * BLOCK + 10, moments=pilot, start=2 * BLOCK)[0])
    for other in (small, resumed):
        assert np.array_equal(whole.markov, other.markov) and np.array_equal(whole.markov_std, other.markov_std)
    other_seed = markov_lsq(run(3 * BLOCK + 10, dataclasses.replace(design, seed=5))[0])
    assert not np.array_equal(whole.markov, other_seed.markov)


def test_the_design_is_checked_once_and_names_the_wrong_setting():
    with pytest.raises(ValueError, match="ExperimentDesign: eps must be a finite number > 0, found 0"):
        ExperimentDesign(0, 12, 6)
    with pytest.raises(ValueError, match="ExperimentDesign: max_lag must be >= 0, found -1"):
        ExperimentDesign(0.1, 12, -1)
    with pytest.raises(ValueError, match=r"ExperimentDesign: V_sqrt must be square, found \(2, 3\)"):
        ExperimentDesign(0.1, 12, 6, V_sqrt=np.ones((2, 3)))
    lin = LinearChain(n=4, decay=0.5)
    with pytest.raises(ValueError, match=r"random_experiments: the design's W_sqrt must have shape \(2, 2\)"):
        random_experiments(CheckedModel(lin, "lin"), lin.x0, np.zeros((10, 2)),
                           ExperimentDesign(0.1, 12, 6, W_sqrt=np.eye(3)), 64)


def test_a_stochastic_model_is_seeded_per_rollout_and_reproducible():
    inner = SeededNoisy(n=4, decay=0.5)
    model = CheckedModel(inner, "noisy")
    assert model.stochastic and model.seeded
    N, K, L = 10, 12, 6
    d1, d2 = ExperimentDesign(0.1, K, L, seed=1), ExperimentDesign(0.1, K, L, seed=2)
    a = markov_lsq(random_experiments(model, inner.x0, np.zeros((N, 2)), d1, 100)[0])
    b = markov_lsq(random_experiments(CheckedModel(SeededNoisy(n=4, decay=0.5), "noisy"), inner.x0,
                                      np.zeros((N, 2)), d1, 100)[0])
    c = markov_lsq(random_experiments(model, inner.x0, np.zeros((N, 2)), d2, 100)[0])
    assert np.array_equal(a.markov, b.markov)
    assert not np.array_equal(a.markov, c.markov)
    h = exact_markov(inner.A, inner.B, inner.C, K, N)
    mask = window_mask(K, N, L)
    z = ((a.markov - h) / np.where(a.markov_std > 0, a.markov_std, 1))[mask]
    assert a.markov_std[mask].min() > 0 and np.sqrt(np.mean(z ** 2)) < 1.5      # its own noise, measured
    # a model that does not take seeds is stepped without them
    assert not CheckedModel(LinearChain(n=4), "lin").seeded


def test_too_few_experiments_are_refused():
    m = Moments(5, 5, 2, 1, 4)
    m.add(np.ones((3, 5, 2)), np.ones((3, 6, 1)))
    with pytest.raises(ValueError, match="at least"):
        markov_lsq(m)
