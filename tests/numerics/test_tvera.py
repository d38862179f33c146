"""TV-ERA against systems with known Markov parameters and known minimal order."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from soc_cli.errors import NumericalError
from soc_cli.numerics.identification.tvera import (
    hankel,
    markov_rel_error,
    roundoff_floor,
    select_order,
    tvera,
    tvera_stacked,
)
from soc_cli.numerics.linear import rom_markov

N, P, Q = 60, 6, 6
N_Y, N_U, N_MIN, N_X = 3, 2, 6, 40
EXTRA = 4  # experiments run beyond N + p - 1, as the stages may do


def _rot(theta):
    return np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])


def _minimal_ltv(K, rng):
    """Smooth 6-state LTV system: three damped rotations with slowly varying angles."""
    B0, B1 = rng.standard_normal((6, N_U)), rng.standard_normal((6, N_U))
    C0, C1 = rng.standard_normal((N_Y, 6)), rng.standard_normal((N_Y, 6))
    upper = 0.2 * np.triu(rng.standard_normal((6, 6)), 2)
    A = np.zeros((K, 6, 6))
    B = np.zeros((K, 6, N_U))
    C = np.zeros((K + 1, N_Y, 6))
    for k in range(K):
        for i, (rho, theta) in enumerate([(0.95, 0.3), (0.8, 1.1), (0.6, 2.0)]):
            A[k, 2 * i : 2 * i + 2, 2 * i : 2 * i + 2] = rho * _rot(theta + 0.2 * np.sin(0.1 * k + i))
        A[k] += upper * (1 + 0.3 * np.cos(0.07 * k))
        B[k] = B0 + 0.3 * np.sin(0.13 * k) * B1
    for k in range(K + 1):
        C[k] = C0 + 0.3 * np.cos(0.11 * k) * C1
    return A, B, C


def _hidden_ltv(K, seed=0):
    """The 6-state system plus 34 decaying unobservable states, mixed by an orthogonal T."""
    rng = np.random.default_rng(seed)
    A6, B6, C6 = _minimal_ltv(K, rng)
    n_e = N_X - N_MIN
    T, _ = np.linalg.qr(rng.standard_normal((N_X, N_X)))
    decay = rng.uniform(0.3, 0.9, n_e)
    A21 = 0.3 * rng.standard_normal((n_e, N_MIN))
    A = np.zeros((K, N_X, N_X))
    B = np.zeros((K, N_X, N_U))
    C = np.zeros((K + 1, N_Y, N_X))
    for k in range(K):
        A[k, :N_MIN, :N_MIN] = A6[k]
        A[k, N_MIN:, :N_MIN] = A21 * np.cos(0.05 * k)
        A[k, N_MIN:, N_MIN:] = np.diag(decay * (1 + 0.05 * np.sin(0.2 * k)))
        A[k] = T @ A[k] @ T.T
        B[k, :N_MIN] = B6[k]
        B[k, N_MIN:] = rng.standard_normal((n_e, N_U))
        B[k] = T @ B[k]
    for k in range(K + 1):
        C[k, :, :N_MIN] = C6[k]
        C[k] = C[k] @ T.T
    return A, B, C, (A6, B6, C6)


def _markov_truth(A, B, C):
    """h[k, j] = C_k A_{k-1} ... A_{j+1} B_j by propagating each impulse forward in time."""
    K = A.shape[0]
    h = np.zeros((K + 1, K, C.shape[1], B.shape[2]))
    for j in range(K):
        x = B[j]
        for k in range(j + 1, K + 1):
            h[k, j] = C[k] @ x
            if k < K:
                x = A[k] @ x
    return h


@pytest.fixture(scope="session")
def hidden():
    K = N + P - 1 + EXTRA
    A, B, C, minimal = _hidden_ltv(K)
    return {"markov": _markov_truth(A, B, C)[:, :N], "full": (A, B, C), "minimal": minimal}


@pytest.fixture(scope="session")
def realization(hidden):
    return tvera(hidden["markov"], N, P, Q)


def _below_diagonal(m, n):
    return np.tril(np.ones((m, n), dtype=bool), k=-1)


# --- recovery of a known system ------------------------------------------------------------


def test_auto_order_finds_minimal_order_and_reachable_ranks_at_start(realization):
    expected = np.full(N + 1, N_MIN)
    expected[:3] = [0, N_U, 2 * N_U]  # rank of H_k is limited by k n_u before k = 3
    np.testing.assert_array_equal(realization.order, expected)
    assert realization.A.shape == (N, N_MIN, N_MIN)
    assert realization.B.shape == (N, N_MIN, N_U)
    assert realization.C.shape == (N + 1, N_Y, N_MIN)
    assert realization.singular_values.shape == (N + 1, min(P * N_Y, Q * N_U))


def test_time_varying_order_is_zero_padded(realization):
    n = realization.order
    assert not np.any(realization.C[0])
    for k in range(N):
        assert not np.any(realization.A[k, n[k + 1] :]) and not np.any(realization.A[k, :, n[k] :])
        assert not np.any(realization.B[k, n[k + 1] :])
    assert not np.any(realization.C[1, :, n[1] :])


@pytest.mark.parametrize("extra", [0, EXTRA])
def test_rom_reproduces_every_markov_parameter(hidden, extra):
    markov = hidden["markov"][: N + P + extra]  # K = N + p - 1 exactly, or more
    rom = tvera(markov, N, P, Q)
    h_rom = rom_markov(rom.A, rom.B, rom.C)
    truth = markov[: N + 1]
    below = _below_diagonal(N + 1, N)
    scale = np.abs(truth).max()
    np.testing.assert_allclose(h_rom[below], truth[below], rtol=0, atol=1e-8 * scale)
    assert not np.any(h_rom[~below])
    assert markov_rel_error(h_rom, markov, N) < 1e-8


def test_rom_markov_matches_forward_propagation(hidden):
    A6, B6, C6 = hidden["minimal"]
    truth = _markov_truth(A6[:N], B6[:N], C6[: N + 1])
    np.testing.assert_allclose(rom_markov(A6[:N], B6[:N], C6[: N + 1]), truth, rtol=0, atol=1e-13)


def test_hankel_factors_as_observability_times_reachability(hidden):
    A6, B6, C6 = hidden["minimal"]
    k = 10
    O = np.vstack([C6[k + r] @ _transition(A6, k + r, k) for r in range(P)])
    R = np.hstack([_transition(A6, k, k - c) @ B6[k - 1 - c] for c in range(Q)])
    H = hankel(hidden["markov"], k, P, Q)
    np.testing.assert_allclose(H, O @ R, rtol=0, atol=1e-12 * np.abs(H).max())
    assert np.linalg.matrix_rank(H) == N_MIN


def _transition(A, k, j):
    """A_{k-1} ... A_j (identity for k == j)."""
    out = np.eye(A.shape[1])
    for i in range(j, k):
        out = A[i] @ out
    return out


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), spread=st.floats(0.0, 1.0))
def test_identified_markov_is_invariant_under_time_varying_coordinates(hidden, seed, spread):
    """x'_k = T_k^{-1} x_k leaves h[k, j] unchanged; the identified ROM must not notice either."""
    A, B, C = hidden["full"]
    rng = np.random.default_rng(seed)
    T = np.empty((C.shape[0], N_X, N_X))
    for k in range(C.shape[0]):
        U, _ = np.linalg.qr(rng.standard_normal((N_X, N_X)))
        Vq, _ = np.linalg.qr(rng.standard_normal((N_X, N_X)))
        T[k] = U @ np.diag(np.exp(spread * rng.uniform(-1, 1, N_X))) @ Vq  # cond <= e^{2 spread}
    A_t = np.linalg.solve(T[1:], A @ T[:-1])
    B_t = np.linalg.solve(T[1:], B)
    C_t = C @ T
    markov_t = _markov_truth(A_t, B_t, C_t)[:, :N]
    rom_t = tvera(markov_t, N, P, Q)
    np.testing.assert_array_equal(rom_t.order, tvera(hidden["markov"], N, P, Q).order)
    h_rom_t = rom_markov(rom_t.A, rom_t.B, rom_t.C)
    below = _below_diagonal(N + 1, N)
    truth = hidden["markov"][: N + 1]
    np.testing.assert_allclose(h_rom_t[below], truth[below], rtol=0, atol=1e-8 * np.abs(truth).max())


def test_order_cap_truncation_reduces_error_monotonically(hidden):
    errors = {}
    for cap in (2, 4, 6):
        rom = tvera(hidden["markov"], N, P, Q, order=cap)
        np.testing.assert_array_equal(rom.order, np.minimum([0, 2, 4] + [6] * (N - 2), cap))
        errors[cap] = markov_rel_error(rom_markov(rom.A, rom.B, rom.C), hidden["markov"], N)
    assert errors[6] < 1e-8 < errors[4] < errors[2]


# --- stacked output blocks (performance outputs) ----------------------------------------


@pytest.fixture(scope="session")
def with_z(hidden):
    """The hidden system with 3 more outputs z_k = G_k x6_k on its minimal part (x6 = (T' x)[:6]):
    the stacked [y; z] has the same minimal order 6."""
    rng = np.random.default_rng(9)
    A6, B6, C6 = hidden["minimal"]
    G0, G1 = rng.standard_normal((3, N_MIN)), rng.standard_normal((3, N_MIN))
    G = np.stack([G0 + 0.3 * np.sin(0.05 * k) * G1 for k in range(C6.shape[0])])
    return _markov_truth(A6, B6, G)[:, :N], _markov_truth(A6, B6, C6)[:, :N]


@pytest.mark.parametrize("z_scale", [1.0, 1e-6, 1e6])
def test_stacked_blocks_share_one_rom_whatever_their_units(with_z, z_scale):
    h_z, h_y = with_z
    rz, scales = tvera_stacked([h_y, z_scale * h_z], N, P, Q)
    assert rz.C.shape == (N + 1, N_Y + 3, N_MIN)
    expected = np.full(N + 1, N_MIN)
    expected[:3] = [0, N_U, 2 * N_U]
    np.testing.assert_array_equal(rz.order, expected)
    h = rom_markov(rz.A, rz.B, rz.C)
    below = _below_diagonal(N + 1, N)
    for rows, truth in ((slice(0, N_Y), h_y), (slice(N_Y, None), z_scale * h_z)):
        truth = truth[: N + 1]
        np.testing.assert_allclose(h[:, :, rows][below], truth[below], rtol=0, atol=1e-8 * np.abs(truth).max())
    # the Frobenius norms of the blocks over what TV-ERA reads
    read = _below_diagonal(N + P, N)
    np.testing.assert_allclose(scales, [np.linalg.norm(h_y[: N + P][read]),
                                        z_scale * np.linalg.norm(h_z[: N + P][read])], rtol=1e-12)
    # the scaled Hankel matrices, hence A and B and the singular values, do not see z's units
    ref, _ = tvera_stacked([h_y, h_z], N, P, Q)
    np.testing.assert_allclose(rz.singular_values, ref.singular_values, rtol=1e-10, atol=1e-14)


def test_a_weak_block_is_not_drowned_by_a_strong_one(hidden):
    """z sees 2 states that y does not, at 1e-9 of y's size. Stacked unscaled, their Hankel
    directions fall below rank_tol and z is lost; scaled, both blocks keep their states."""
    A6, B6, C6 = hidden["minimal"]
    rng = np.random.default_rng(4)
    K = A6.shape[0]
    A = np.zeros((K, 8, 8))
    A[:, :6, :6] = A6
    A[:, 6:, 6:] = 0.7 * _rot(0.5)
    B = np.concatenate([B6, np.broadcast_to(rng.standard_normal((2, N_U)), (K, 2, N_U))], axis=1)
    C_y = np.concatenate([C6, np.zeros((K + 1, N_Y, 2))], axis=2)
    C_z = np.concatenate([np.zeros((K + 1, 3, 6)), np.broadcast_to(rng.standard_normal((3, 2)), (K + 1, 3, 2))], axis=2)
    h_y = _markov_truth(A, B, C_y)[:, :N]
    h_z = 1e-9 * _markov_truth(A, B, C_z)[:, :N]
    plain = tvera(np.concatenate([h_y, h_z], axis=2), N, P, Q)
    assert plain.order.max() == 6
    assert markov_rel_error(rom_markov(plain.A, plain.B, plain.C[:, N_Y:]), h_z, N) > 0.5
    rz, _ = tvera_stacked([h_y, h_z], N, P, Q)
    assert rz.order.max() == 8
    h = rom_markov(rz.A, rz.B, rz.C)
    assert markov_rel_error(h[:, :, :N_Y], h_y, N) < 1e-8
    assert markov_rel_error(h[:, :, N_Y:], h_z, N) < 1e-8


def test_stacked_blocks_must_agree_on_time_and_inputs(with_z):
    h_z, h_y = with_z
    with pytest.raises(ValueError, match="blocks must agree"):
        tvera_stacked([h_y, h_z[..., :1]], N, P, Q)
    with pytest.raises(ValueError, match="floors"):
        tvera_stacked([h_y, h_z], N, P, Q, floors=[0.0])


# --- round-off floor -----------------------------------------------------------------------


def test_roundoff_floor_formula_and_scaling():
    eps = np.finfo(float).eps
    base = roundoff_floor(150.0, 1e-3, 6, 4, 5, 5)
    assert base == pytest.approx(100 * eps * 150.0 / 1e-3 * np.sqrt(30 * 20))
    assert roundoff_floor(300.0, 1e-3, 6, 4, 5, 5) == pytest.approx(2 * base)
    assert roundoff_floor(150.0, 2e-3, 6, 4, 5, 5) == pytest.approx(base / 2)
    assert roundoff_floor(150.0, 1e-3, 24, 4, 5, 5) == pytest.approx(2 * base)
    assert roundoff_floor(150.0, 1e-3, 6, 4, 5, 5, safety=10.0) == pytest.approx(base / 10)


def test_roundoff_floor_separates_cancellation_noise_from_response(hidden):
    """Markov parameters by differencing outputs of size 1e3: the floor sits above the noise."""
    y_scale, impulse = 1e3, 1e-6
    markov = hidden["markov"]
    y_nominal = np.full(markov.shape[2:3], y_scale)[None, None, :, None]
    noisy = ((y_nominal + impulse * markov) - y_nominal) / impulse
    floor = roundoff_floor(y_scale + np.abs(impulse * markov).max(), impulse, P, Q, N_Y, N_U)
    tails = []
    for k in range(3, N + 1):
        s = np.linalg.svd(hankel(noisy, k, P, Q), compute_uv=False)
        tails.append(s[N_MIN])
        assert s[N_MIN - 1] > 100 * floor  # the true response stands far above
    # Deterministic bound: entry errors <= eps y_scale / impulse, spectral norm <= sqrt(mn) x that.
    assert max(tails) <= floor / 100
    assert max(tails) > 0  # the differencing really did leave round-off behind
    rom = tvera(noisy, N, P, Q, rank_tol=0.0, floor=floor)
    assert rom.order[3:].tolist() == [N_MIN] * (N - 2)
    without_floor = tvera(noisy, N, P, Q, rank_tol=0.0, floor=0.0)
    assert without_floor.order.max() > N_MIN  # round-off alone would be fitted as states


# --- building blocks -----------------------------------------------------------------------


def test_hankel_matches_hand_built_blocks():
    K, n_cols, n_y, n_u = 7, 5, 2, 3
    markov = np.zeros((K + 1, n_cols, n_y, n_u))
    for k in range(K + 1):
        for j in range(min(k, n_cols)):
            markov[k, j] = 1000 * k + 100 * j + 10 * np.arange(n_y)[:, None] + np.arange(n_u)
    h = lambda k, j: markov[k, j] if j >= 0 else np.zeros((n_y, n_u))  # noqa: E731
    expected = np.block([[h(2 + r, 1 - c) for c in range(3)] for r in range(4)])
    np.testing.assert_array_equal(hankel(markov, 2, 4, 3), expected)
    expected_shift = np.block([[h(3 + r, 1 - c) for c in range(3)] for r in range(4)])
    np.testing.assert_array_equal(hankel(markov, 2, 4, 3, shift=1), expected_shift)
    assert not np.any(hankel(markov, 0, 4, 3))
    assert hankel(markov, 5, 2, 2).shape == (2 * n_y, 2 * n_u)
    with pytest.raises(ValueError, match="K = 7"):
        hankel(markov, 5, 4, 3)


@pytest.mark.parametrize(
    ("s", "rank_tol", "floor", "cap", "expected"),
    [
        ([10, 1, 1e-3, 1e-9, 0], 1e-8, 0.0, None, 3),
        ([10, 1, 1e-3, 1e-9, 0], 0.0, 0.0, None, 4),
        ([10, 1, 1e-3, 1e-9, 0], 1e-3, 0.0, None, 2),
        ([10, 1, 1e-3, 1e-9, 0], 1e-8, 0.5, None, 2),
        ([10, 1, 1e-3, 1e-9, 0], 1e-8, 1.0, None, 1),  # strictly above the floor
        ([10, 1, 1e-3, 1e-9, 0], 1e-8, 0.0, 1, 1),
        ([10, 1, 1e-3, 1e-9, 0], 1e-8, 0.0, 5, 3),  # a cap does not add states
        ([0, 0, 0], 1e-8, 0.0, None, 0),
        ([], 1e-8, 0.0, None, 0),
    ],
)
def test_select_order_cases(s, rank_tol, floor, cap, expected):
    assert select_order(np.array(s, dtype=float), rank_tol, floor, cap) == expected


@pytest.mark.parametrize(
    ("s", "rank_tol", "floor", "cap"),
    [([1, 2], 1e-8, 0.0, None), ([1, -1], 1e-8, 0.0, None), ([1], 1.0, 0.0, None),
     ([1], 1e-8, -1.0, None), ([1], 1e-8, 0.0, -1), ([[1]], 1e-8, 0.0, None)],
)
def test_select_order_rejects_bad_arguments(s, rank_tol, floor, cap):
    with pytest.raises(ValueError, match="select_order"):
        select_order(np.array(s, dtype=float), rank_tol, floor, cap)


def test_markov_rel_error_uses_only_strictly_lower_entries_up_to_N():
    markov_exp = np.zeros((5, 3, 1, 1))
    markov_exp[1, 0] = 3.0
    markov_exp[2, 1] = 4.0
    markov_exp[4, 2] = 99.0  # beyond k = N: not compared
    rom = markov_exp[:4].copy()
    rom[2, 1] = 5.0  # error 1
    rom[1, 1] = 7.0  # j >= k: ignored
    assert markov_rel_error(rom, markov_exp, 3) == pytest.approx(1.0 / 5.0)
    assert markov_rel_error(np.zeros((4, 3, 1, 1)), np.zeros((5, 3, 1, 1)), 3) == 0.0


# --- errors --------------------------------------------------------------------------------


def test_too_few_output_times_is_a_value_error(hidden):
    with pytest.raises(ValueError, match=r"N \+ p - 1 = 65"):
        tvera(hidden["markov"][: N + P - 1], N, P, Q)


@pytest.mark.parametrize(
    "shape", [(N + P, N, N_Y), (N + P, N - 1, N_Y, N_U), (N + P, N, 0, N_U)]
)
def test_bad_markov_shape_is_a_value_error(shape):
    with pytest.raises(ValueError, match="markov"):
        tvera(np.zeros(shape), N, P, Q)


def test_order_above_hankel_rank_limit_is_a_value_error(hidden):
    with pytest.raises(ValueError, match=r"min\(p n_y, q n_u\)"):
        tvera(hidden["markov"], N, P, Q, order=Q * N_U + 1)


def test_non_finite_markov_parameter_names_k(hidden):
    markov = hidden["markov"].copy()
    markov[17, 5, 0, 1] = np.nan
    with pytest.raises(NumericalError, match="k=17"):
        tvera(markov, N, P, Q)
    markov = hidden["markov"].copy()
    markov[5, 17] = np.inf  # j >= k is never read
    tvera(markov, N, P, Q)


def test_no_response_is_a_numerical_error():
    with pytest.raises(NumericalError, match="order 0"):
        tvera(np.zeros((N + P, N, N_Y, N_U)), N, P, Q)


def test_noise_floor_is_the_frobenius_norm_of_the_standard_errors_hankel_matrix():
    from soc_cli.numerics.identification.tvera import noise_floor

    rng = np.random.default_rng(3)
    N, p, q = 7, 3, 2
    std = rng.random((N + p, N, 2, 3))
    floors = noise_floor(std, N, p, q, safety=2.0)
    for k in range(N + 1):
        blocks = [[std[k + r, k - 1 - c] if k - 1 - c >= 0 else np.zeros((2, 3)) for c in range(q)] for r in range(p)]
        assert np.isclose(floors[k], 2.0 * np.linalg.norm(np.block(blocks)))


def test_a_floor_per_k_is_applied_at_its_k():
    from soc_cli.numerics.identification.tvera import hankel, select_order, tvera

    rng = np.random.default_rng(4)
    N, p, q = 8, 3, 3
    h = rng.standard_normal((N + p, N, 2, 2))
    s = np.array([np.linalg.svd(hankel(h, k, p, q), compute_uv=False) for k in range(N + 1)])
    floors = np.where(np.arange(N + 1) % 2 == 0, s[:, 1] * 1.0001, s[:, 3] * 1.0001)  # order 1 at even k, 3 at odd
    rz = tvera(h, N, p, q, floor=floors)
    want = [select_order(s[k], 1e-8, floors[k]) for k in range(N + 1)]
    assert list(rz.order) == want and want[2] == 1 and want[3] == 3
