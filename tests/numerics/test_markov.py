"""Impulse experiments: exact Markov parameters of a known linear system, lag-limited runs
(identify.max_lag) against the every-lag reference, chunking invariance, the state deviations
they report (performance outputs), on an executor's tasks."""

import pickle

import numpy as np
import pytest

from soc_cli.executors import Executor
from soc_cli.models import CheckedModel
from soc_cli.models.heat1d import Heat1D
from soc_cli.numerics.identification.markov import StateProjection, impulse_experiments
from soc_cli.numerics.identification.tvera import markov_rel_error, tvera, tvera_stacked
from soc_cli.numerics.linear import rom_markov
from tests.plugins.linear import LinearChain

N, P, Q = 30, 4, 4


class ReversedTasks(Executor):
    """A test double of a remote executor, in this process: tasks of ``size`` rollouts, their
    shared input, tasks and results pickled as on a worker, run and finished in reverse task
    order (``map`` still yields them in task order): an order-dependent sum would show."""

    def __init__(self, model, size: int) -> None:
        super().__init__(model)
        self.size, self.tasks = size, []

    def _chunk_size(self, total: int, steps: int, item_bytes: int) -> int:
        return self.size

    def _completions(self, fn, tasks, shared):
        self.tasks.append(len(tasks))
        shared = pickle.loads(pickle.dumps(shared))
        for i in reversed(range(len(tasks))):
            result = fn(self.model, shared, pickle.loads(pickle.dumps(tasks[i])))
            yield i, True, pickle.loads(pickle.dumps(result))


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


def sensitive_chain(n_u: int, steps: int = N):
    """A linear chain whose rows are computed on their own (batch-invariant bits), run from
    x0 = 0 under a zero nominal: its state deviations x_k / eps have full mantissas, so a sum
    taken in another order shows in the last bits (heat1d's, differences of nearby states of
    ~100 F, have ~40 significant bits and their short sums are exact in any order). With
    n_u = 1 one-sided a j-block is one row: a product over several blocks' rows is a gemm where
    the block's own is a gemv, with other bits."""
    from tests.plugins.executor_models import RowwiseChain

    model = CheckedModel(RowwiseChain(n=40, n_u=n_u, n_y=2, decay=0.95), "chain")
    return model, np.zeros(40), np.zeros((steps, n_u))


@pytest.mark.parametrize("n_u, central", [(1, False), (2, True)])
def test_projected_states_are_the_same_bits_on_any_split(n_u, central):
    """StateProjection on an executor: each task projects its impulse times' j-blocks (one BLAS
    product per block) into its slice, merged in task order; coordinates and energy identical to
    one local task whatever the tasks and chunks."""
    model, x0, u = sensitive_chain(n_u)
    U = np.linalg.qr(np.random.default_rng(5).standard_normal((40, 6)))[0]
    runs = {}
    for name, kw in {"here": {}, "one task": {"executor": Executor(model)}, "chunks": {"max_rollouts": 7},
                     "tasks": {"executor": ReversedTasks(model, 5)},
                     "tasks, chunks": {"executor": ReversedTasks(model, 11), "max_rollouts": 5}}.items():
        sink = StateProjection(U, N + 2, N, n_u, central=central)
        exp = impulse_experiments(model, x0, u, 0.01, N + 2, central=central, max_lag=9, on_states=sink, **kw)
        runs[name] = (sink, exp)
        if isinstance(kw.get("executor"), ReversedTasks):
            assert kw["executor"].tasks[0] > 2                          # several tasks did run
    ref, ref_exp = runs["here"]
    assert np.abs(ref.markov).max() > 0
    for name, (sink, exp) in runs.items():
        assert np.array_equal(sink.markov, ref.markov), name
        assert sink.energy == ref.energy, name
        assert np.array_equal(exp.markov, ref_exp.markov), name


def test_a_plain_callable_sink_gets_whole_j_blocks_in_one_local_task():
    """A lambda is no distributable sink: it runs here even with an executor, and every call
    holds whole j-blocks (both signs of a central pair), also in small chunks."""
    model = CheckedModel(Heat1D(n=20), "heat1d")
    u = np.random.default_rng(3).uniform(0, 5, (N, model.n_u))
    block = 2 * model.n_u
    seen = []
    ex = ReversedTasks(model, 7)
    exp = impulse_experiments(model, model.initial_state(), u, 0.01, N + 2, central=True, max_lag=9,
                              max_rollouts=3 * block + 5, executor=ex,
                              on_states=lambda k, j, i, D: seen.append((j.copy(), i.copy())))
    assert ex.tasks == []                                                  # no task left this process
    for j, i in seen:
        assert j.size % block == 0
        assert np.array_equal(j, np.repeat(np.arange(j[0], j[0] + j.size // block), block))
        assert np.array_equal(i, np.tile(np.repeat(np.arange(model.n_u), 2), j.size // block))
    plain = impulse_experiments(model, model.initial_state(), u, 0.01, N + 2, central=True, max_lag=9)
    np.testing.assert_array_equal(exp.markov, plain.markov)


def test_a_state_projection_refuses_calls_that_split_a_j_block():
    sink = StateProjection(np.eye(6)[:, :2], 10, 8, 2, central=True)
    D = np.ones((4, 6))
    sink(3, np.array([1, 1, 1, 1]), np.array([0, 0, 1, 1]), D)               # one whole block
    with pytest.raises(ValueError, match="whole j-blocks"):
        sink(3, np.array([1, 1, 2, 2]), np.array([0, 0, 1, 1]), D)           # halves of two
    with pytest.raises(ValueError, match="whole j-blocks"):
        sink(3, np.array([1, 1, 1, 1]), np.array([0, 1, 0, 1]), D)           # rows not (i, sign)
