"""The optimize stage's fused per-step passes against the numpy expressions they replace, bit for bit.

The truths are numpy's own operations: the EnKF's member mean and anomalies ``E.mean(axis=1)``,
``E - mean`` (soc_cli/numerics/planning/enkf.py: member_anomalies), the Gauss-Newton normal
equations' scaled differences ``(X[1:a+1] - X[0]) * scale[:, None] (* root_q)``
(soc_cli/numerics/planning/belief.py: scaled_differences, here of rows 1..a from row 0) and the analysis step's own formula —
since a compiled pass must not move any figure of an artifact.
"""

import numpy as np
import pytest

from soc_cli.numerics import jit, threads
from soc_cli.numerics.planning import enkf
from soc_cli.numerics.planning.belief import scaled_differences

needs_numba = pytest.mark.skipif(jit.numba_module()[0] is None, reason="numba is not importable here")

SHAPES = [(1, 2, 1), (1, 20, 10_000), (3, 7, 129), (5, 31, 1001)]


@pytest.fixture(params=[1, 3], ids=["one thread", "three threads"])
def thread_count(request, monkeypatch):
    """The compiled passes on one thread, and split over three (every call split: the threshold
    is for speed only); the bits must be the same."""
    for name in ("MIN_UPDATES", "READ_UPDATES", "COPY_UPDATES", "PRODUCT_UPDATES"):
        monkeypatch.setattr(threads, name, 1)
    with threads.use_threads(request.param):
        yield request.param


def ensemble(seed, a, m, n, nominal=True):
    """An (a, m, n) ensemble; with ``nominal`` a strided view (a nominal row after the members,
    as propagate's batch holds it)."""
    rng = np.random.default_rng(seed)
    X = 150.0 + 3.0 * rng.standard_normal((a, m + 1, n))
    return X[:, :m] if nominal else np.ascontiguousarray(X[:, :m])


@pytest.mark.parametrize("compiled", [pytest.param(True, marks=needs_numba), False])
@pytest.mark.parametrize("a, m, n", SHAPES)
@pytest.mark.parametrize("nominal", [True, False])
def test_member_anomalies_give_numpys_bits(monkeypatch, thread_count, compiled, a, m, n, nominal):
    if not compiled:
        monkeypatch.setenv("SOC_KERNEL", "lapack")
    E = ensemble(a * m + n, a, m, n, nominal)
    mean, A = enkf.member_anomalies(E)
    truth = E.mean(axis=1)
    assert np.array_equal(mean, truth)
    assert np.array_equal(A, E - E.mean(axis=1, keepdims=True))
    out = np.full((a, m, n), np.nan)
    assert enkf.member_anomalies(E, out)[1] is out and np.array_equal(out, A)


@pytest.mark.parametrize("compiled", [pytest.param(True, marks=needs_numba), False])
@pytest.mark.parametrize("a, m, n", SHAPES)
def test_member_anomalies_after_an_update_give_numpys_bits(monkeypatch, thread_count, compiled, a, m, n):
    """``add=``: the update added in place (``E + G``), then the mean and anomalies of the sum."""
    if not compiled:
        monkeypatch.setenv("SOC_KERNEL", "lapack")
    E = ensemble(a + m + n, a, m, n, nominal=True)
    G = np.random.default_rng(n).standard_normal((a, m, n))
    truth = E + G
    mean, A = enkf.member_anomalies(E, add=G)
    assert np.array_equal(E, truth)
    assert np.array_equal(mean, truth.mean(axis=1))
    assert np.array_equal(A, truth - truth.mean(axis=1, keepdims=True))


@pytest.mark.parametrize("compiled", [pytest.param(True, marks=needs_numba), False])
@pytest.mark.parametrize("a, n", [(1, 1), (9, 10_000), (117, 333)])
@pytest.mark.parametrize("weighted", [False, True])
def test_scaled_differences_give_numpys_bits(monkeypatch, compiled, a, n, weighted):
    if not compiled:
        monkeypatch.setenv("SOC_KERNEL", "lapack")
    rng = np.random.default_rng(a + n)
    X = 150.0 + rng.standard_normal((a + 4, n))        # rows beyond a + 1 are not read
    step = rng.choice([-1e-2, 1e-2], a) * rng.uniform(0.5, 2.0, a)
    root_w = 0.37
    root_q = np.sqrt(rng.uniform(0.0, 2.0, n)) if weighted else None
    truth = (X[1:a + 1] - X[0]) * (root_w / step[:, None])   # what belief.py computed before
    if weighted:
        truth *= root_q
    out = np.full((a, n), np.nan)
    scaled_differences(X[1:a + 1], X[0], root_w / step, root_q, out)
    assert np.array_equal(out, truth)


@pytest.mark.parametrize("via", ["outputs", "members"])
@pytest.mark.parametrize("a, m, n, n_y", [(1, 20, 1, 9), (2, 20, 63, 9), (3, 7, 200, 2), (2, 20, 10_007, 9),
                                          (1, 31, 100_003, 12)])
def test_the_member_update_on_threads_is_one_product(thread_count, via, a, m, n, n_y):
    """Split by states over the threads, the update is numpy's one batched product, bit for bit
    (its parts' bounds on multiples of 64 states keep BLAS's register tiles where they were)."""
    rng = np.random.default_rng(a + m + n)
    Ax = rng.standard_normal((a, m, n))
    Ay = rng.standard_normal((a, m, n_y))
    gain_in = rng.standard_normal((a, n_y, m))
    if via == "outputs":
        truth = np.matmul(np.swapaxes(gain_in, 1, 2), np.matmul(np.swapaxes(Ay, 1, 2), Ax) / (m - 1))
    else:
        truth = np.matmul(np.swapaxes(Ay @ gain_in / (m - 1), 1, 2), Ax)
    assert np.array_equal(enkf.member_update(Ax, Ay, gain_in, via), truth)
    out = np.full((a, m, n), np.nan)
    assert enkf.member_update(Ax, Ay, gain_in, via, out=out) is out and np.array_equal(out, truth)


@pytest.mark.parametrize("via", ["outputs", "members"])
def test_analysis_in_place_is_the_analysis(via, monkeypatch):
    """The in-place analysis propagate runs (scratch buffers, ``out=`` products) is
    ``E + P^xy (P^y)^-1 innov`` computed the textbook way, bit for bit."""
    a, m, n, n_y = 2, 12, 500, 4 if via == "outputs" else 9
    rng = np.random.default_rng(7)
    X = 100.0 + rng.standard_normal((a, m + 1, n))
    E = X[:, :m]
    H = rng.standard_normal((n_y, n))
    Eo = E @ H.T
    y = rng.standard_normal((a, n_y))
    v = rng.standard_normal((m, n_y))
    V = np.eye(n_y)
    # the textbook expressions (the code before the in-place version)
    Ax = E - E.mean(axis=1, keepdims=True)
    Ay = Eo - Eo.mean(axis=1, keepdims=True)
    Py = np.swapaxes(Ay, 1, 2) @ Ay / (m - 1) + V
    gain_in = np.linalg.solve(Py, np.swapaxes(y[:, None, :] - (Eo + v), 1, 2))
    if via == "outputs":
        upd = np.swapaxes(gain_in, 1, 2) @ (np.swapaxes(Ay, 1, 2) @ Ax / (m - 1))
    else:
        upd = np.swapaxes(Ay @ gain_in / (m - 1), 1, 2) @ Ax
    truth = E + upd
    assert np.array_equal(enkf.enkf_analysis(E, Eo, y, v, V), truth)
    enkf._analysis(E, Eo, y, v, V, None, E, np.empty((a, m, n)))      # in place, as propagate runs it
    assert np.array_equal(X[:, :m], truth)


@pytest.mark.parametrize("compiled", [pytest.param(True, marks=needs_numba), False])
@pytest.mark.parametrize("weighted", [False, True])
def test_cost_residuals_are_numpys_expression(monkeypatch, thread_count, compiled, weighted):
    """The Gauss-Newton residuals: ``sqrt(w_k / n_x) (mu_k - target)`` (times ``sqrt(q)``), the
    covariance and control terms after them, as numpy's expression and concatenation give them."""
    from soc_cli.numerics.cost import TaskCost
    from soc_cli.numerics.planning.belief import cost_residuals

    if not compiled:
        monkeypatch.setenv("SOC_KERNEL", "lapack")
    rng = np.random.default_rng(11)
    C, N, n_x, n_u = 3, 5, 1001, 2
    q = rng.uniform(0.0, 2.0, n_x) if weighted else None
    cost = TaskCost(150.0 + rng.standard_normal(n_x), rng.uniform(0.0, 1.0, N + 1), 0.01, 0.1, 3.0,
                    np.ones(N + 1, bool), None, None, state_weight=q)
    means = 150.0 + 3.0 * rng.standard_normal((C, N, n_x))
    traces = rng.uniform(0.0, 5.0, (C, N))
    U = rng.uniform(0.0, 20.0, (C, N, n_u))
    root = np.sqrt(cost.weights[1:] / n_x)[None, :, None]
    if weighted:
        root = root * np.sqrt(q)
    truth = np.concatenate([(root * (means - cost.target)).reshape(C, -1),
                            np.sqrt(0.1 * traces / n_x), np.sqrt(0.01) * U.reshape(C, -1)], axis=1)
    assert np.array_equal(cost_residuals(cost, means, traces, U), truth)


@pytest.mark.parametrize("compiled", [pytest.param(True, marks=needs_numba), False])
@pytest.mark.parametrize("fuse_bytes", [None, 1])        # the default tiles, and tiles of 64 states
@pytest.mark.parametrize("via", ["outputs", "members"])
@pytest.mark.parametrize("a, m, n, n_y", [(1, 20, 10_000, 9), (2, 10, 4_097, 4), (3, 7, 200, 2), (1, 50, 1_000, 5),
                                          (1, 11, 70_001, 4)])
def test_anomalies_and_update_tile_by_tile_are_the_two_passes_bits(monkeypatch, thread_count, compiled, fuse_bytes,
                                                                    via, a, m, n, n_y):
    """enkf.anomalies_update (the forecast's anomalies made a tile of states at a time and read by
    the update's products in cache) against its truth, numpy's E.mean(axis=1) and one batched
    product of the update's formula on the whole anomalies: bit for bit, in every tiling (a short
    last tile included) and on one or three threads; the E given as propagate's strided view."""
    if not compiled:
        monkeypatch.setenv("SOC_KERNEL", "lapack")
    if fuse_bytes is not None:
        monkeypatch.setattr(enkf, "_FUSE_BYTES", fuse_bytes)
    E = ensemble(a + m + n, a, m, n, nominal=True)
    rng = np.random.default_rng(n_y)
    Ay = rng.standard_normal((a, m, n_y))
    gain_in = rng.standard_normal((a, n_y, m))
    Ax = E - E.mean(axis=1, keepdims=True)
    if via == "outputs":
        truth = np.matmul(np.swapaxes(gain_in, 1, 2), np.matmul(np.swapaxes(Ay, 1, 2), Ax) / (m - 1))
    else:
        truth = np.matmul(np.swapaxes(Ay @ gain_in / (m - 1), 1, 2), Ax)
    out = np.full((a, m, n), np.nan)
    mean, update = enkf.anomalies_update(E, Ay, gain_in, via, out=out)
    assert update is out
    assert np.array_equal(mean, E.mean(axis=1)) and np.array_equal(update, truth)
