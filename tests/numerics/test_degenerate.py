"""The design's and the oracle's handling of degenerate tasks (weights.degenerate_terminal,
weights.with_floor), against scipy's DARE and the exact finite-horizon LQG."""

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from soc_cli.errors import NumericalError
from soc_cli.numerics.control.lqg import lqr_gains
from soc_cli.numerics.control.weights import degenerate_terminal, with_floor


def _degenerate(seed=2, n=4, n_u=2, rho=1.3):
    """D12 = I: the inputs cancel z, Q - M R^-1 M' = 0, A has unstable modes."""
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, n))
    A *= rho / np.abs(np.linalg.eigvals(A)).max()
    B = rng.standard_normal((n, n_u))
    C1 = rng.standard_normal((n_u, n))
    return A, B, C1.T @ C1, np.eye(n_u), C1.T


def test_a_degenerate_task_gets_the_dares_stabilizing_solution_and_stays_bounded():
    A, B, Q, R, M = _degenerate()
    N = 400
    As, Bs = np.repeat(A[None], N, 0), np.repeat(B[None], N, 0)
    Q_N, R_d, note, floor = degenerate_terminal(As, Bs, Q, R, M, np.zeros_like(Q))
    X = solve_discrete_are(A, B, Q, R, s=M)
    assert np.allclose(Q_N, X, rtol=1e-9, atol=1e-9 * np.abs(X).max())
    assert R_d is R and note.startswith("degenerate task: ") and floor > 0
    L, S = lqr_gains(As, Bs, Q, R, Q_N, M)
    assert np.allclose(S[0], X, rtol=1e-7, atol=1e-7 * np.abs(X).max())    # a fixed point: stationary gains
    assert np.abs(np.linalg.eigvals(A - B @ L[0])).max() < 1
    L0, _ = lqr_gains(As, Bs, Q, R, np.zeros_like(Q), M)                      # terminal weight 0: not stabilizing
    assert np.abs(np.linalg.eigvals(A - B @ L0[0])).max() > 1


def test_a_regular_task_is_left_alone_and_a_singular_R_gets_its_floor():
    A, B, Q, R, M = _degenerate(rho=0.9)       # stable: detectable, nothing to do
    As, Bs = np.repeat(A[None], 5, 0), np.repeat(B[None], 5, 0)
    Q_N0 = np.zeros_like(Q)
    out = degenerate_terminal(As, Bs, Q + np.eye(4), R, None, Q_N0)
    assert out[0] is Q_N0 and out[1] is R and out[2] is None and out[3] == 0.0
    R_sing = np.diag([1.0, 0.0])
    Q_N, R_d, note, floor = degenerate_terminal(As, Bs, Q + np.eye(4), R_sing, None, Q_N0)
    assert "R is singular (1 free input direction(s))" in note and floor == 0.0 and Q_N is Q_N0
    assert R_d[0, 0] == 1.0 and R_d[1, 1] > 0 and np.linalg.eigvalsh(R_d)[0] > 0


def test_with_floor_retries_only_a_breakdown_of_a_degenerate_task():
    calls = []

    def solve(eps):
        calls.append(eps)
        if eps == 0.0:
            raise NumericalError("LQR (lqr_gains): breakdown at k=7: cost-to-go S is indefinite; hint")
        return "gains"

    result, note = with_floor(solve, 0.5, "degenerate task: ...")
    assert result == "gains" and calls == [0.0, 0.5]
    assert note == "degenerate task: ...; state-weight floor 0.5 I (without it: breakdown at k=7)"
    with pytest.raises(NumericalError):
        with_floor(solve, 0.0, None)
    assert with_floor(lambda eps: eps, 0.5, "n") == (0.0, "n")
