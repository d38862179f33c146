"""The streaming POD (randomized range finder + Rayleigh-Ritz) against numpy's SVD of the
stacked snapshots, and the performance experiments against a linear system's exact U' A^m B."""

import pickle

import numpy as np
import pytest

from soc_cli.executors import Executor
from soc_cli.models import CheckedModel
from soc_cli.models.heat1d import Heat1D
from soc_cli.numerics.identification.markov import impulse_experiments, performance_experiments
from soc_cli.numerics.identification.pod import RangeSketch, pod_basis, rademacher, ritz_pod
from tests.numerics.test_markov import ReversedTasks, sensitive_chain
from tests.plugins.linear import LinearChain

N = 24


def _sines(k):
    return np.sin(np.linspace(0, np.pi, 60)[None, :] * np.arange(1, k + 1)[:, None])


@pytest.fixture(scope="module")
def heat_snapshots():
    """Every state deviation of the impulse experiments on a 40-point slab, stored: (M, 40)."""
    model = CheckedModel(Heat1D(n=40), "heat1d")
    u = np.random.default_rng(2).uniform(0, 5, (N, model.n_u))
    rows = []
    impulse_experiments(model, model.initial_state(), u, 0.01, N + 3, max_lag=12,
                        on_states=lambda k, j, i, D: rows.append(D.copy()))
    return model, u, np.concatenate(rows)


def _sin_angles(U, V):
    """Sines of the principal angles between the column spaces of U and V (orthonormal), from
    the residual (I - U U') V, accurate for small angles."""
    return np.linalg.svd(V - U @ (U.T @ V), compute_uv=False)


def test_a_sketch_as_wide_as_the_state_gives_numpys_svd_to_round_off(heat_snapshots):
    _, _, D = heat_snapshots
    _, s, Vt = np.linalg.svd(D, full_matrices=False)
    pod = pod_basis(D, modes=6, oversample=40)   # l = 46 >= n_x = 40: Q spans everything
    np.testing.assert_allclose(pod.s, s[:6], rtol=1e-12)
    for q in range(6):   # each mode, up to its sign (fixed: largest entry positive)
        assert abs(abs(Vt[q] @ pod.U[:, q]) - 1) < 1e-10
        assert pod.U[np.argmax(np.abs(pod.U[:, q])), q] > 0
    np.testing.assert_allclose(pod.U.T @ pod.U, np.eye(6), atol=1e-14)
    assert pod.outside < 1e-14
    assert pod.captured == pytest.approx(np.sum(s[:6] ** 2) / np.sum(s**2), rel=1e-12)
    assert pod.total == pytest.approx(np.sum(D * D), rel=1e-12)


def test_a_narrow_sketch_still_finds_the_leading_modes(heat_snapshots):
    """l = 4 + 20 < n_x = 40: the range finder's error is set by the spectrum beyond l."""
    _, _, D = heat_snapshots
    _, s, Vt = np.linalg.svd(D, full_matrices=False)
    pod = pod_basis(D, modes=4, oversample=20)
    np.testing.assert_allclose(pod.s, s[:4], rtol=1e-8)
    assert _sin_angles(Vt[:4].T, pod.U).max() < 1e-3   # measured 8e-5 (no power iteration)
    optimal = np.sum(s[:4] ** 2) / np.sum(s**2)
    assert optimal - 1e-7 < pod.captured <= optimal + 1e-12   # second order in the angles
    # What the sketch missed: no less than the best 24-dimensional subspace misses, and within
    # Halko et al.'s expected bound (1 + k / (p - 1)) sum_{j>k} s_j^2 for k = 4, p = 20.
    tail = lambda m: np.sum(s[m:] ** 2) / np.sum(s**2)  # noqa: E731
    assert tail(24) * (1 - 1e-9) <= pod.outside <= (1 + 4 / 19) * tail(4)


def test_fewer_independent_snapshots_than_modes_gives_fewer_modes():
    D = np.random.default_rng(0).standard_normal((50, 3)) @ _sines(3)   # rank 3 in R^60
    pod = pod_basis(D, modes=5)
    assert pod.U.shape == (60, 3) and pod.s.shape == (3,)
    np.testing.assert_allclose(pod.s, np.linalg.svd(D, compute_uv=False)[:3], rtol=1e-12)
    # the three modes span the snapshots exactly
    np.testing.assert_allclose(D - (D @ pod.U) @ pod.U.T, 0, atol=1e-12 * np.abs(D).max())


def test_the_test_matrix_is_random_access_and_balanced():
    j, i = np.arange(300), np.arange(300) % 5
    Om = rademacher(7, 11, j, i, 40)
    assert set(np.unique(Om)) == {-1.0, 1.0}
    np.testing.assert_array_equal(rademacher(7, 11, j[100:150], i[100:150], 40), Om[100:150])
    assert not np.array_equal(rademacher(7, 12, j, i, 40), Om)       # another time
    assert not np.array_equal(rademacher(8, 11, j, i, 40), Om)       # another key
    np.testing.assert_array_equal(rademacher(7, 11, j, i, 10), Om[:, :10])
    assert abs(Om.mean()) < 0.02
    gram = Om.T @ Om / Om.shape[0]   # E[omega omega'] = I: columns nearly orthonormal
    assert np.abs(gram - np.eye(40)).max() < 0.3


def _blocks(rng, impulses=30, rows=3, n_x=12, times=(4, 5, 6)):
    """Snapshots of ``impulses`` j-blocks of ``rows`` each at a few output times: [(k, j, i, D)]."""
    j, i = np.repeat(np.arange(impulses), rows), np.tile(np.arange(rows), impulses)
    return [(k, j, i, rng.standard_normal((j.size, n_x))) for k in times]


def _sketch(calls, cuts, rows=3, parts=False):
    """The sketch of ``calls`` fed in calls of whole j-blocks cut at the impulse times ``cuts``
    (every output time of a cut before the next cut, as in a chunk), into one sketch or, with
    ``parts``, into one part per cut merged in order after a round trip through pickle."""
    sketch = RangeSketch(12, 5, key=3)
    bounds = [0, *cuts, calls[0][1][-1] + 1]
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        target = sketch.parts()(lo, hi) if parts else sketch
        for k, j, i, D in calls:
            target(k, j[lo * rows:hi * rows], i[lo * rows:hi * rows], D[lo * rows:hi * rows])
        target.retire(hi - 1)
        if parts:
            sketch.merge(pickle.loads(pickle.dumps(target)))
    return sketch


def test_the_sketch_is_the_same_bits_however_the_j_blocks_are_split():
    """Each j-block's product on its own, its partial summed over k in order, the partials
    added over a fixed binary tree of the impulse times: the same bits for every block-aligned
    split, in one sketch or merged from parts (a task's); D' Omega to round-off."""
    calls = _blocks(np.random.default_rng(1))
    whole = _sketch(calls, [])
    for cuts, parts in (([1], False), ([5, 13], False), (list(range(1, 30)), False), ([5, 13], True),
                        ([7, 8, 16, 29], True), (list(range(1, 30)), True)):
        other = _sketch(calls, cuts, parts=parts)
        np.testing.assert_array_equal(other.Y, whole.Y, err_msg=f"{cuts} {parts}")
        assert other.snapshots == whole.snapshots == 270
    D = np.concatenate([D for _, _, _, D in calls])
    Om = np.concatenate([rademacher(3, k, j, i, 5) for k, j, i, _ in calls])
    np.testing.assert_allclose(whole.Y, D.T @ Om, rtol=0, atol=1e-12)
    # O(log N) memory: the nodes left are the binary digits of 30 = 16 + 8 + 4 + 2
    assert [(level, index) for level, index, _ in _sketch(calls, [5, 13], parts=True)._stack] == \
        [(4, 0), (3, 2), (2, 6), (1, 14)]


def test_the_sketch_refuses_split_or_retired_blocks():
    (k, j, i, D), *_ = _blocks(np.random.default_rng(1))
    sketch = RangeSketch(12, 5)
    with pytest.raises(ValueError, match="whole j-blocks"):
        sketch(k, j[:7], i[:7], D[:7])                   # two blocks and a third of one
    sketch(k, j[:9], i[:9], D[:9])
    sketch.retire(1)
    with pytest.raises(ValueError, match="impulse time 1 was retired"):
        sketch(k + 1, j[3:9], i[3:9], D[3:9])
    early = sketch.parts()(0, 2)
    early(k, j[:6], i[:6], D[:6])
    with pytest.raises(ValueError, match="increasing impulse times"):
        sketch.merge(early)


def test_ritz_pod_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="ritz_pod"):
        ritz_pod(np.eye(4)[:, :2], np.zeros((5, 3)), 2, 1.0)


# --- the performance experiments ----------------------------------------------------------


@pytest.mark.parametrize("central", [False, True])
def test_performance_outputs_of_a_linear_system_are_its_exact_pod_and_markov(central):
    """LinearChain: the snapshots are A^(k-j-1) B[:, i]; z's Markov parameters U' A^(k-j-1) B."""
    chain = LinearChain(n=8, n_u=2, n_y=2)
    model = CheckedModel(chain, "chain")
    u = np.random.default_rng(0).uniform(-1, 1, (N, 2))
    K, lag = N + 3, 9
    pe = performance_experiments(model, chain.x0, u, 0.01, K, modes=3, central=central, max_lag=lag)
    snaps, truth_x = [], np.zeros((K + 1, N, 8, 2))
    for k in range(K + 1):
        for j in range(min(k, N)):
            if k - j - 1 <= lag:
                truth_x[k, j] = np.linalg.matrix_power(chain.A, k - j - 1) @ chain.B
                snaps.append(truth_x[k, j].T)
    _, s, Vt = np.linalg.svd(np.concatenate(snaps), full_matrices=False)
    np.testing.assert_allclose(pe.pod.s, s[:3], rtol=1e-9)
    assert _sin_angles(Vt[:3].T, pe.pod.U).max() < 1e-9
    truth_z = np.einsum("xr,kjxu->kjru", pe.pod.U, truth_x)
    np.testing.assert_allclose(pe.markov_z, truth_z, rtol=0, atol=1e-10)
    # the outputs' experiments are the usual ones, and both passes are counted
    plain = impulse_experiments(model, chain.x0, u, 0.01, K, central=central, max_lag=lag)
    np.testing.assert_array_equal(pe.outputs.markov, plain.markov)
    assert pe.outputs.model_steps == 2 * plain.model_steps


@pytest.mark.parametrize("n_u, central", [(1, False), (3, False), (2, True)])
def test_performance_experiments_are_the_same_bits_on_any_executor_and_chunking(n_u, central):
    """Both passes in one local task, in small chunks, on one task of an executor, and on an
    executor's tasks finished in reverse order (with chunks inside them): every result identical
    (on a model whose deviations have full mantissas: tests/numerics/test_markov.sensitive_chain)."""
    model, x0, u = sensitive_chain(n_u, N)
    block = n_u * (2 if central else 1)
    settings = {"here": {}, "chunks": {"max_rollouts": 7}, "more chunks": {"max_rollouts": 12 * block},
                "one task": {"executor": Executor(model)}, "tasks": {"executor": ReversedTasks(model, 2 * block + 1)},
                "tasks, chunks": {"executor": ReversedTasks(model, 7 * block), "max_rollouts": 30 * block}}
    runs = {name: performance_experiments(model, x0, u, 0.01, N + 3, modes=4, max_lag=12, central=central, **kw)
            for name, kw in settings.items()}
    for name in ("tasks", "tasks, chunks"):
        assert min(settings[name]["executor"].tasks) > 2             # both passes ran several tasks
    ref = runs["here"]
    assert ref.pod.U.shape == (40, 4)
    for name, pe in runs.items():
        for field in ("U", "s", "V", "total", "outside"):
            assert np.array_equal(getattr(pe.pod, field), getattr(ref.pod, field)), (name, field)
        assert pe.pod.captured == ref.pod.captured, name
        assert np.array_equal(pe.markov_z, ref.markov_z), name
        assert np.array_equal(pe.outputs.markov, ref.outputs.markov), name
        assert np.array_equal(pe.outputs.y_nominal, ref.outputs.y_nominal), name
    assert runs["one task"].outputs.model_steps == ref.outputs.model_steps
