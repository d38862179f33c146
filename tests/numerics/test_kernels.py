"""The fused per-step sweep of evaluate (soc_cli/numerics/simulation/kernels.py) against numpy.

The truths are numpy's own operations: the task's state term (TaskCost.state_term), the band
test ``all(|x - target| <= band)`` and the block sums ``sum(axis=0)`` of ``e`` and ``e * e`` —
bit for bit, since the compiled sweep must not move any figure of an artifact.
"""

import numpy as np
import pytest

from soc_cli.numerics import jit, threads
from soc_cli.numerics.cost import TaskCost
from soc_cli.numerics.simulation import kernels

needs_numba = pytest.mark.skipif(jit.numba_module()[0] is None, reason="numba is not importable here")

# sizes across numpy's pairwise-sum cases: < 8, one leaf (<= 128), split halves, deep trees
SIZES = [(1, 1), (3, 7), (8, 5), (7, 9), (50, 100), (51, 128), (120, 129), (100, 1000), (53, 10_007), (2, 300_001)]


def batch(seed, R, n):
    rng = np.random.default_rng(seed)
    x = 150.0 + 3.0 * rng.standard_normal((R, n))
    x[0, :: max(1, n // 3)] = 150.0 + 3.0          # exactly on the band's edge: inside
    return x, 150.0 + rng.standard_normal(n), np.full(n, 150.0) + rng.uniform(-1, 1, n)


def numpy_truth(x, x_ref, target, band, w, k, block):
    weights = np.full(k + 1, w)
    d = x - target
    ok = None if band is None else np.all(np.abs(d) <= band, axis=1)
    e = x - x_ref
    blocks = [e[b:b + block] for b in range(0, x.shape[0], block)]
    with np.errstate(invalid="ignore"):
        state = weights[k] * np.mean((x - target) ** 2, axis=-1)    # TaskCost.state_term's numpy expression
    return (state, ok, np.array([b.sum(axis=0) for b in blocks]), np.array([(b * b).sum(axis=0) for b in blocks]))


@needs_numba
@pytest.mark.parametrize("R, n", SIZES)
@pytest.mark.parametrize("band", [None, 3.0, 0.5])
def test_the_compiled_sweep_gives_numpys_bits(R, n, band):
    x, x_ref, target = batch(R * 7 + n, R, n)
    state, ok, total, squares = numpy_truth(x, x_ref, target, band, 0.37, 4, 50)
    got = kernels._compiled_statistics(x, x_ref, target, band, 0.37, 50)
    assert np.array_equal(got.state, state)
    assert np.array_equal(got.total, total) and np.array_equal(got.squares, squares)
    assert (got.in_band is None) == (band is None)
    if band is not None:
        assert np.array_equal(got.in_band, ok)


@needs_numba
@pytest.mark.parametrize("count", [2, 3])
@pytest.mark.parametrize("R, n", [(3, 7), (7, 9), (51, 128), (53, 10_007)])
def test_the_sweep_on_threads_gives_numpys_bits(monkeypatch, count, R, n):
    # every batch split (the threshold is for speed only): part i takes columns i of every run
    # and runs i; a run outside the band only in the last part's columns must come out outside
    monkeypatch.setattr(threads, "MIN_UPDATES", 1)
    x, x_ref, target = batch(R + 3 * n, R, n)
    x[R - 1, n - 1] = target[n - 1] + 10.0
    x[0, 0] = np.nan
    for band in (None, 3.0):
        state, ok, total, squares = numpy_truth(x, x_ref, target, band, 0.37, 4, 50)
        with threads.use_threads(count):
            got = kernels._compiled_statistics(x, x_ref, target, band, 0.37, 50)
        assert np.array_equal(got.state, state, equal_nan=True)
        assert np.array_equal(got.total, total, equal_nan=True)
        assert np.array_equal(got.squares, squares, equal_nan=True)
        if band is None:
            assert got.in_band is None
        else:
            assert np.array_equal(got.in_band, ok) and not ok[R - 1] and not ok[0]


@needs_numba
@pytest.mark.parametrize("count", [1, 3])
@pytest.mark.parametrize("R, n", SIZES)
def test_the_state_terms_are_numpys_mean(monkeypatch, count, R, n):
    """kernels.state_terms, which TaskCost.state_term uses where every state weighs alike, is
    numpy's ``w_k * mean((x - target)^2, axis=-1)`` bit for bit, on one thread or split by runs."""
    monkeypatch.setattr(threads, "MIN_UPDATES", 1)
    x, _, target = batch(R * 5 + n, R, n)
    x[-1, n // 2] = np.nan
    w = np.linspace(0.1, 2.0, 5)
    truth = w[3] * np.mean((x - target) ** 2, axis=-1)
    with threads.use_threads(count):
        got = kernels.state_terms(x, target, w[3])
    assert np.array_equal(got, truth, equal_nan=True) and np.isnan(got[-1])
    cost = TaskCost(target, w, 0.01, 0.0, None, np.ones(5, bool), None, None)
    assert np.array_equal(cost.state_term(3, x), truth, equal_nan=True)
    # where it does not apply (float32, a strided view), state_term is numpy's own expression
    assert kernels.state_terms(x.astype(np.float32), target, 1.0) is None
    if n > 1:
        view = x[:, ::2]
        assert kernels.state_terms(view, target[::2], 1.0) is None
        short = TaskCost(target[::2], w, 0.01, 0.0, None, np.ones(5, bool), None, None)
        assert np.array_equal(short.state_term(3, view), w[3] * np.mean((view - target[::2]) ** 2, axis=-1),
                              equal_nan=True)


@pytest.mark.parametrize("R, n", SIZES[:6])
def test_the_numpy_reference_is_numpys_passes(R, n):
    x, x_ref, target = batch(R + n, R, n)
    state, ok, total, squares = numpy_truth(x, x_ref, target, 3.0, 2.0, 1, 50)
    got = kernels._reference(x, x_ref, target, 3.0, 2.0, 50)
    assert np.array_equal(got.state, state) and np.array_equal(got.in_band, ok)
    assert np.array_equal(got.total, total) and np.array_equal(got.squares, squares)


@needs_numba
def test_a_runs_results_do_not_depend_on_its_batch():
    x, x_ref, target = batch(3, 100, 1000)
    whole = kernels._compiled_statistics(x, x_ref, target, 3.0, 1.0, 50)
    for lo in (0, 50):
        part = kernels._compiled_statistics(x[lo:lo + 50], x_ref, target, 3.0, 1.0, 50)
        assert np.array_equal(part.state, whole.state[lo:lo + 50])
        assert np.array_equal(part.total[0], whole.total[lo // 50])


@needs_numba
def test_nan_is_outside_the_band_and_the_state_term_is_nan():
    x, x_ref, target = batch(5, 4, 200)
    x[2, 17] = np.nan
    got = kernels._compiled_statistics(x, x_ref, target, 1e9, 1.0, 50)
    assert got.in_band.tolist() == [True, True, False, True]
    assert np.isnan(got.state[2]) and np.isfinite(got.state[[0, 1, 3]]).all()


def test_soc_kernel_lapack_keeps_the_numerics_off_numba(monkeypatch):
    monkeypatch.setenv("SOC_KERNEL", "lapack")
    assert not jit.enabled()


@pytest.mark.parametrize("compiled", [True, False])
@pytest.mark.parametrize("count", [1, 2, 3])
@pytest.mark.parametrize("R, n", [(3, 7), (7, 9), (120, 129), (101, 1000), (53, 10_007)])
def test_block_sums_added_into_the_callers_rows_are_numpys_additions(monkeypatch, compiled, count, R, n):
    """``into``: the sweep adds its block sums into the caller's rows, block after block, tile by
    tile. The truth: numpy's ``row += block_sum_j`` for j = 0, 1, ... onto rows that already hold
    sums (as evaluate's do after its first batch), with -0.0, NaN and inf among them."""
    if compiled and jit.numba_module()[0] is None:
        pytest.skip("numba is not importable here")
    monkeypatch.setattr(threads, "MIN_UPDATES", 1)
    if not compiled:
        monkeypatch.setenv("SOC_KERNEL", "lapack")
    x, x_ref, target = batch(R * 5 + n, R, n)
    x[R - 1, 0] = x_ref[0]                    # e = +0.0 for one run
    rng = np.random.default_rng(n)
    before = (rng.standard_normal(n), rng.uniform(0, 5, n))
    before[0][:3] = (-0.0, np.inf, np.nan)[:min(3, n)]
    state, ok, total, squares = numpy_truth(x, x_ref, target, 3.0, 0.37, 4, 50)
    want = [b.copy() for b in before]
    for j in range(total.shape[0]):
        want[0] += total[j]
        want[1] += squares[j]
    rows = [b.copy() for b in before]
    with threads.use_threads(count):
        got = kernels.step_statistics(x, x_ref, target, 3.0, 0.37, 50, into=(rows[0], rows[1]))
    assert got.total is None and got.squares is None
    assert rows[0].tobytes() == want[0].tobytes() and rows[1].tobytes() == want[1].tobytes()
    assert np.array_equal(got.state, state) and np.array_equal(got.in_band, ok)
    with pytest.raises(ValueError, match="into"):
        kernels.step_statistics(x, x_ref, target, 3.0, 0.37, 50, into=(rows[0][:-1] if n > 1 else np.zeros(2), rows[1]))
