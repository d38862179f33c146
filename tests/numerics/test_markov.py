"""Impulse experiments: exact Markov parameters of a known linear system, lag-limited runs
(identify.max_lag) against the every-lag reference, chunking invariance."""

import numpy as np
import pytest

from soc_cli.models import CheckedModel
from soc_cli.models.heat1d import Heat1D
from soc_cli.numerics.markov import impulse_experiments
from soc_cli.numerics.tvera import markov_rel_error, rom_markov, tvera
from tests.plugins.linear import LinearChain

N, P, Q = 30, 4, 4


def exact_markov(chain, K):
    h = np.zeros((K + 1, N, chain.n_y, chain.n_u))
    for k in range(K + 1):
        for j in range(min(k, N)):
            h[k, j] = chain.C @ np.linalg.matrix_power(chain.A, k - j - 1) @ chain.B
    return h


@pytest.mark.parametrize("max_lag", [None, 7, 12])
@pytest.mark.parametrize("rollouts", [10**6, 5])
def test_a_linear_system_gives_exact_markov_parameters_up_to_max_lag(max_lag, rollouts):
    chain = LinearChain(n=6, n_u=2, n_y=2)
    u = np.random.default_rng(0).uniform(-1, 1, (N, 2))
    K = N + P - 1
    exp = impulse_experiments(CheckedModel(chain, "chain"), chain.x0, u, 0.01, K, max_rollouts=rollouts,
                              max_lag=max_lag)
    truth = exact_markov(chain, K)
    k, j = np.meshgrid(np.arange(K + 1), np.arange(N), indexing="ij")
    lag = k - j - 1
    measured = (lag >= 0) if max_lag is None else (lag >= 0) & (lag <= max_lag)
    np.testing.assert_allclose(exp.markov[measured], truth[measured], rtol=0, atol=1e-10)
    assert not np.any(exp.markov[~measured])
    # the nominal outputs are the noise-free rollout's
    x, y = chain.x0.copy(), [chain.C @ chain.x0]
    u_ext = np.concatenate([u, np.repeat(u[-1:], K - N, axis=0)])
    for kk in range(K):
        x = chain.A @ x + chain.B @ u_ext[kk]
        y.append(chain.C @ x)
    np.testing.assert_allclose(exp.y_nominal, np.array(y), rtol=0, atol=1e-12)


def test_a_lag_limited_run_builds_the_same_rom_for_far_fewer_steps():
    """TV-ERA reads lags up to p + q - 1 only: limiting the experiments to those changes no bit
    of the ROM that matters, and costs n_u N L steps instead of about n_u N^2 / 2."""
    model = CheckedModel(Heat1D(n=30), "heat1d")
    u = np.full((N, model.n_u), 2.0)
    K = N + P - 1
    full = impulse_experiments(model, model.initial_state(), u, 0.01, K)
    short = impulse_experiments(model, model.initial_state(), u, 0.01, K, max_lag=P + Q - 1)
    lag = np.arange(K + 1)[:, None] - np.arange(N)[None, :] - 1
    kept = (lag >= 0) & (lag <= P + Q - 1)
    np.testing.assert_allclose(short.markov[kept], full.markov[kept], rtol=0, atol=1e-12)
    assert short.model_steps < 0.5 * full.model_steps
    rz_full = tvera(full.markov, N, P, Q, rank_tol=1e-8, floor=0.0)
    rz_short = tvera(short.markov, N, P, Q, rank_tol=1e-8, floor=0.0)
    np.testing.assert_array_equal(rz_short.order, rz_full.order)
    np.testing.assert_allclose(rom_markov(rz_short.A, rz_short.B, rz_short.C),
                               rom_markov(rz_full.A, rz_full.B, rz_full.C), rtol=0, atol=1e-9)
    # the error over the measured entries only
    err = markov_rel_error(rom_markov(rz_short.A, rz_short.B, rz_short.C), short.markov, N, P + Q - 1)
    err_full_window = markov_rel_error(rom_markov(rz_full.A, rz_full.B, rz_full.C), full.markov, N, P + Q - 1)
    assert err == pytest.approx(err_full_window, rel=1e-6)


def test_chunking_does_not_change_a_bit():
    model = CheckedModel(Heat1D(n=20), "heat1d")
    u = np.random.default_rng(3).uniform(0, 5, (N, model.n_u))
    runs = [impulse_experiments(model, model.initial_state(), u, 0.01, N + 2, max_rollouts=b, max_lag=9)
            for b in (10**6, 7, 2)]
    for other in runs[1:]:
        np.testing.assert_array_equal(other.markov, runs[0].markov)
        np.testing.assert_array_equal(other.y_nominal, runs[0].y_nominal)
