"""The full-order LQG oracle: its gains against the exact matrices of a linear model, the memory
it holds against the arrays it must keep, its progress through every phase, and the Riccati
recursions' memory-lean mode (same bits, no per-step S or P)."""

import tracemalloc
from types import SimpleNamespace

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from soc_cli.errors import NumericalError
from soc_cli.numerics.control.controllers import (CONTROLLERS, ControllerInputs, oracle_bytes,
                                                   oracle_progress_total)
from soc_cli.numerics.control.lqg import kalman_gains, lqr_gains
from soc_cli.numerics.linear import ROM, Gains, Nominal, NoiseModel
from soc_cli.numerics.simulation.linearize import jacobians
from tests.plugins.linear import LinearChain

N = 12


def inputs(m, N=N, progress=None):
    u = np.full((N, m.n_u), 0.5)
    x = m.nominal(u)
    w = np.linspace(0.1, 1.0, N + 1)
    # the oracle reads the nominal, the task (uniform state weight, no performance outputs), R and
    # the noise; the ROM and its gains are not its business (order-1 stand-ins)
    rom = ROM(A=np.zeros((N, 1, 1)), B=np.zeros((N, 1, m.n_u)), C=np.zeros((N + 1, m.n_y, 1)))
    gains = Gains(L=np.zeros((N, m.n_u, 1)), K=np.zeros((N + 1, 1, m.n_y)))
    return ControllerInputs(
        model=m, nominal=Nominal(u=u, y=m.observe(x), x=x), rom=rom, gains=gains,
        noise=NoiseModel(W=0.05 * np.eye(m.n_u), V=0.02 * np.eye(m.n_y), initial_var=np.full(m.n_x, 0.3)),
        cost=SimpleNamespace(weights=w, state_weight=None, performance=None, rate_weight=None), R=0.1 * np.eye(m.n_u),
        progress=progress,
    )


def test_the_oracle_gains_are_the_lqg_of_the_exact_linear_model():
    """On a linear model the central differences recover A, B, C, so the oracle's gains are the
    LQR and Kalman gains of the model's own matrices with Q_k = w_k I / n_x."""
    m = LinearChain(n=6, n_u=2, n_y=2, decay=0.85, seed=4)
    inp = inputs(m)
    controller, steps = CONTROLLERS["oracle"].build(inp)
    assert steps == N * 2 * (m.n_x + m.n_u)
    n = m.n_x
    A, B, C = (np.repeat(M[None], T, 0) for M, T in ((m.A, N), (m.B, N), (m.C, N + 1)))
    w = inp.cost.weights
    L, _ = lqr_gains(A, B, w[:-1, None, None] * np.eye(n) / n, inp.R, w[-1] * np.eye(n) / n)
    K, _ = kalman_gains(A, B, C, inp.noise.W, inp.noise.V, np.diag(inp.noise.initial_var))
    np.testing.assert_allclose(controller.L, L, rtol=1e-7, atol=1e-10)
    np.testing.assert_allclose(controller.K, K, rtol=1e-7, atol=1e-10)


def test_the_lean_recursions_give_the_same_bits_as_the_stored_ones():
    """keep=False (no S or P per step) and a per-step weight function change no bit of the gains."""
    m = LinearChain(n=7, n_u=2, n_y=3, decay=0.9, seed=1)
    inp = inputs(m)
    A, B, C, _ = jacobians(m, inp.nominal.x, inp.nominal.u)
    n, w = m.n_x, inp.cost.weights
    L, S = lqr_gains(A, B, w[:-1, None, None] * np.eye(n) / n, inp.R, w[-1] * np.eye(n) / n)
    L2, S2 = lqr_gains(A, B, lambda k: w[k] * np.eye(n) / n, inp.R, w[-1] * np.eye(n) / n, keep=False)
    K, P = kalman_gains(A, B, C, inp.noise.W, inp.noise.V, np.diag(inp.noise.initial_var))
    K2, P2 = kalman_gains(A, B, C, inp.noise.W, inp.noise.V, np.diag(inp.noise.initial_var), keep=False)
    assert S2 is None and P2 is None and S.shape == (N + 1, n, n) and P.shape == (N + 1, n, n)
    assert np.array_equal(L, L2) and np.array_equal(K, K2)
    controller, _ = CONTROLLERS["oracle"].build(inp)
    assert np.array_equal(controller.L, L) and np.array_equal(controller.K, K)


def test_the_oracle_holds_only_the_jacobians_and_the_gains():
    """Peak traced memory of the build is oracle_bytes within a factor 1.5 (it models the arrays
    exactly), well below the four (N, n_x, n_x) arrays of a build that keeps Q, S and P."""
    m = LinearChain(n=100, n_u=3, n_y=4, decay=0.9, seed=2)
    T = 40
    inp = inputs(m, N=T)
    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        base = tracemalloc.get_traced_memory()[0]
        with threadpool_limits(1, user_api="blas"):   # as in a stage (common.blas_threads)
            controller, _ = CONTROLLERS["oracle"].build(inp)
        peak = tracemalloc.get_traced_memory()[1] - base
    finally:
        tracemalloc.stop()
    estimate = oracle_bytes(T, m.n_x, m.n_u, m.n_y)
    kept = sum(a.nbytes for a in (controller.A, controller.B, controller.C, controller.L, controller.K))
    one_full = 8 * T * m.n_x ** 2
    assert kept <= estimate and estimate / 1.5 <= peak <= 1.5 * estimate, (peak, estimate)
    assert peak < 2 * one_full   # the old build held A, Q, S and P: above 4 * one_full


def test_the_oracle_reports_progress_through_every_phase():
    calls = []
    m = LinearChain(n=5, n_u=2, n_y=2, seed=0)
    CONTROLLERS["oracle"].build(inputs(m, progress=lambda done, total, phase: calls.append((done, total, phase))))
    total = oracle_progress_total(N)
    assert total == CONTROLLERS["oracle"].build_total(N) == 3 * N + 1
    assert {t for _, t, _ in calls} == {total}
    done = [d for d, _, _ in calls]
    assert done == sorted(done) and done[-1] == total
    phases = list(dict.fromkeys(p for _, _, p in calls))
    assert phases == ["linearization", "LQR backward pass", "Kalman forward pass"]
    last = {p: d for d, _, p in calls}
    assert last["linearization"] == N + 1 and last["LQR backward pass"] == 2 * N + 1


def test_the_psd_checks_still_refuse_an_indefinite_weight_and_name_its_eigenvalue():
    """The Cholesky pre-check passes what is PSD within the tolerance; what is not is refused
    with its eigenvalue, as before."""
    n, T = 4, 3
    A = np.repeat(0.9 * np.eye(n)[None], T, 0)
    B = np.repeat(np.eye(n, 2)[None], T, 0)
    Q = np.repeat(np.eye(n)[None], T, 0)
    Q_N = np.diag([1.0, 1.0, 1.0, -1e-12])   # PSD within 1e-8 of its scale: accepted
    lqr_gains(A, B, Q, np.eye(2), Q_N)
    with pytest.raises(NumericalError, match=r"S_N = Q_N is indefinite \(min eigenvalue -0\.5"):
        lqr_gains(A, B, Q, np.eye(2), np.diag([1.0, 1.0, 1.0, -0.5]))
    bad = Q.copy()
    bad[1, 0, 0] = -3.0
    with pytest.raises(NumericalError, match=r"breakdown at k=1: cost-to-go S is indefinite"):
        lqr_gains(A, B, bad, np.eye(2), np.eye(n))
    with pytest.raises(NumericalError, match=r"breakdown at k=1: cost-to-go S is indefinite"):
        lqr_gains(A, B, lambda k: bad[k], np.eye(2), np.eye(n), keep=False)
    nan = Q.copy()
    nan[2, 1, 1] = np.nan
    with pytest.raises(NumericalError, match=r"Q\[k=2\] is not finite"):
        lqr_gains(A, B, nan, np.eye(2), np.eye(n))
