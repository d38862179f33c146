"""Impulse experiments: exact Markov parameters of a known linear system, lag-limited runs
(identify.max_lag) against the every-lag reference, chunking invariance, the state deviations
they report (performance outputs)."""

import numpy as np
import pytest

from soc_cli.models import CheckedModel
from soc_cli.models.heat1d import Heat1D
from soc_cli.numerics.markov import StateProjection, impulse_experiments
from soc_cli.numerics.tvera import markov_rel_error, rom_markov, tvera, tvera_stacked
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


# --- state deviations: the Markov parameters of z = U' (x - xbar) ----------------------------


@pytest.mark.parametrize("central", [False, True])
@pytest.mark.parametrize("max_lag, rollouts", [(None, 10**6), (7, 5)])
def test_projected_states_give_exact_markov_parameters_of_z(central, max_lag, rollouts):
    """z = U' x of a linear chain: markov_z[k, j] = U' A^(k-j-1) B on the measured entries."""
    chain = LinearChain(n=6, n_u=2, n_y=2)
    U = np.linalg.qr(np.random.default_rng(5).standard_normal((6, 3)))[0]
    u = np.random.default_rng(0).uniform(-1, 1, (N, 2))
    K = N + P - 1
    sink = StateProjection(U, K, N, 2, central=central)
    impulse_experiments(CheckedModel(chain, "chain"), chain.x0, u, 0.01, K, central=central,
                        max_rollouts=rollouts, max_lag=max_lag, on_states=sink)
    lag = np.arange(K + 1)[:, None] - np.arange(N)[None, :] - 1
    measured = (lag >= 0) if max_lag is None else (lag >= 0) & (lag <= max_lag)
    truth = np.zeros((K + 1, N, 3, 2))
    for k, j in zip(*np.nonzero(measured)):
        truth[k, j] = U.T @ np.linalg.matrix_power(chain.A, k - j - 1) @ chain.B
    np.testing.assert_allclose(sink.markov, truth, rtol=0, atol=1e-10)
    assert sink.snapshots().shape == (2 * np.count_nonzero(measured), 3)
    energy = sum(np.sum((np.linalg.matrix_power(chain.A, k - j - 1) @ chain.B) ** 2) for k, j in zip(*np.nonzero(measured)))
    assert sink.energy == pytest.approx(energy, rel=1e-8)


def test_reporting_states_changes_no_bit_of_the_outputs():
    model = CheckedModel(Heat1D(n=20), "heat1d")
    u = np.random.default_rng(3).uniform(0, 5, (N, model.n_u))
    seen = []
    plain = impulse_experiments(model, model.initial_state(), u, 0.01, N + 2, max_lag=9)
    watched = impulse_experiments(model, model.initial_state(), u, 0.01, N + 2, max_lag=9,
                                  on_states=lambda k, j, i, D: seen.append((k, j.size, D.shape)))
    np.testing.assert_array_equal(watched.markov, plain.markov)
    np.testing.assert_array_equal(watched.y_nominal, plain.y_nominal)
    assert watched.model_steps == plain.model_steps
    # every measured (k, j, i) reported once: n_u per impulse time and lag 0..9 (or to K)
    lag = np.arange(N + 3)[:, None] - np.arange(N)[None, :] - 1
    assert sum(b for _, b, _ in seen) == model.n_u * np.count_nonzero((lag >= 0) & (lag <= 9))
    assert all(shape == (b, 20) for _, b, shape in seen)


def test_tvera_on_outputs_and_projected_states_reproduces_both():
    """TV-ERA on [y; z] of the chain: one ROM whose C rows give C A^m B and U' A^m B."""
    chain = LinearChain(n=6, n_u=2, n_y=2)
    model = CheckedModel(chain, "chain")
    U = np.linalg.qr(np.random.default_rng(5).standard_normal((6, 4)))[0]
    u = np.random.default_rng(0).uniform(-1, 1, (N, 2))
    K = N + P - 1
    sink = StateProjection(U, K, N, 2)
    exp = impulse_experiments(model, chain.x0, u, 0.01, K, on_states=sink)
    rz, scales = tvera_stacked([exp.markov, sink.markov], N, P, Q)
    assert rz.order.max() == 6   # the chain's own order: z adds outputs, not states
    truth_y, truth_z = exact_markov(chain, K)[: N + 1], np.zeros((N + 1, N, 4, 2))
    for k in range(N + 1):
        for j in range(k):
            truth_z[k, j] = U.T @ np.linalg.matrix_power(chain.A, k - j - 1) @ chain.B
    h = rom_markov(rz.A, rz.B, rz.C)
    np.testing.assert_allclose(h[:, :, :2], truth_y, rtol=0, atol=1e-8 * np.abs(truth_y).max())
    np.testing.assert_allclose(h[:, :, 2:], truth_z, rtol=0, atol=1e-8 * np.abs(truth_z).max())
    below = np.tril(np.ones((N + P, N), dtype=bool), k=-1)
    np.testing.assert_allclose(scales, [np.linalg.norm(exp.markov[: N + P][below]),
                                        np.linalg.norm(sink.markov[: N + P][below])], rtol=1e-12)
