"""Heat2D against exact discrete eigenmodes, an assembled sparse backward-Euler step, and invariants.

Every test runs on both step kernels (tridiag.KERNELS): the fused compiled step and the numpy/LAPACK
reference. The compiled step is also checked against the reference directly, at the end.
"""

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from hypothesis import given, settings
from hypothesis import strategies as st

from soc_cli.errors import ModelError
from soc_cli.models import tridiag
from soc_cli.models.heat2d import Heat2D

# Constant diffusivity: K(x, y, T) = K0.
CONST_K = dict(K_x=0.0, K_T=0.0)


from tests.numerics.kernels import kernel, run as _run  # noqa: F401  (kernel: autouse, every test on both kernels)


# --- a separable eigenmode of the discrete Laplacian ---------------------------------------


def _mode(n, length, p, q):
    """``cos((p + 1/2) pi x / L) cos(q pi y / L)`` on the grid ``x_i = i L/n``, ``y_j = j L/(n-1)``
    (state ``j n + i``) and its exact eigenvalues ``mu_x, mu_y`` for the second differences with
    mirrored ghost nodes at ``x = 0``, ``y = 0``, ``y = L`` and zero at ``x = L``."""
    dx, dy = length / n, length / (n - 1)
    th_x, th_y = (p + 0.5) * np.pi / n, q * np.pi / (n - 1)
    phi = np.outer(np.cos(q * np.pi * np.arange(n) / (n - 1)), np.cos((p + 0.5) * np.pi * np.arange(n) / n))
    mu_x = -4.0 * np.sin(th_x / 2) ** 2 / dx**2
    mu_y = -4.0 * np.sin(th_y / 2) ** 2 / dy**2
    return phi.ravel(), mu_x, mu_y


def _mode_amplitude_after(n, dt, steps, K0=1.5e-3, p=1, q=2, amp=10.0):
    model = Heat2D(n=n, dt=dt, K0=K0, eta=0.0, **CONST_K)
    phi, mu_x, mu_y = _mode(n, model.length, p, q)
    T = _run(model, (model.T_right + amp * phi)[None], np.zeros((1, model.n_u)), steps)[0]
    dev = T - model.T_right
    a = dev @ phi / (phi @ phi)
    shape_error = np.abs(dev - a * phi).max()
    return a / amp, shape_error, K0 * mu_x, K0 * mu_y


def test_one_step_multiplies_the_mode_by_the_douglas_factor():
    # Douglas in Fourier space: G = (1 + dt^2 l_x l_y) / ((1 - dt l_x)(1 - dt l_y)); the mode
    # stays itself (it is an eigenvector of both sweeps) and is scaled by exactly G.
    for n, dt in ((12, 0.25), (40, 2.0)):
        g, shape_error, lx, ly = _mode_amplitude_after(n, dt, 1)
        G = (1 + dt**2 * lx * ly) / ((1 - dt * lx) * (1 - dt * ly))
        assert shape_error < 1e-12 * 150
        assert abs(g - G) < 1e-13


def test_mode_decay_is_first_order_in_dt_against_the_semi_discrete_solution():
    n, t_final = 16, 10.0
    errors = []
    for steps in (10, 20, 40, 80):
        g, _, lx, ly = _mode_amplitude_after(n, t_final / steps, steps)
        errors.append(abs(g - np.exp((lx + ly) * t_final)))
    errors = np.array(errors)
    np.testing.assert_allclose(np.log2(errors[:-1] / errors[1:]), 1.0, atol=0.1)
    # G = 1 + s + s^2 + O(dt^3) with s = dt (l_x + l_y), as backward Euler's 1/(1 - s): the
    # leading error is BE's, t dt lambda^2 / 2 exp(lambda t) (3.2e-3 at dt = 1/8 s, 4 %).
    lam = lx + ly
    leading = t_final * (t_final / 80) * lam**2 / 2 * np.exp(lam * t_final)
    np.testing.assert_allclose(errors[-1], leading, rtol=0.05)


def test_mode_decay_rate_converges_to_the_analytic_rate_to_second_order_in_space():
    # dT/dt = K0 (T_xx + T_yy) with this mode decays at K0 pi^2 ((p + 1/2)^2 + q^2) / L^2.
    K0, p, q, L, dt = 1.5e-3, 1, 2, 0.6, 1e-4  # a tiny dt: the time error (~dt rate^2) is negligible
    exact = K0 * np.pi**2 * ((p + 0.5) ** 2 + q**2) / L**2
    errors = np.array([abs(-np.log(_mode_amplitude_after(n, dt, 1, K0, p, q)[0]) / dt - exact)
                       for n in (8, 16, 32, 64)])
    np.testing.assert_allclose(np.log2(errors[:-1] / errors[1:]), 2.0, atol=0.15)
    assert errors[-1] < 1e-3 * exact


# --- against the assembled backward-Euler and factored-Douglas systems ----------------------


def _operators(model, T):
    """Sparse ``A_x = K D_xx - eta``, ``A_y = K D_yy`` (``K`` at ``T``) and the constant part of the
    Dirichlet edge, assembled from the PDE on the grid (state ``j n + i``), not from the code."""
    n, L = model.n, model.length
    dx, dy = L / n, L / (n - 1)
    Dxx = sp.diags([np.ones(n - 1), -2.0 * np.ones(n), np.ones(n - 1)], [-1, 0, 1]).tolil()
    Dxx[0, 1] = 2.0                   # ghost node at x = 0
    Dyy = sp.diags([np.ones(n - 1), -2.0 * np.ones(n), np.ones(n - 1)], [-1, 0, 1]).tolil()
    Dyy[0, 1] = 2.0                   # ghost nodes at y = 0 and y = L
    Dyy[n - 1, n - 2] = 2.0
    I_n = sp.identity(n)
    x, y = np.tile(np.arange(n) * dx, n), np.repeat(np.arange(n) * dy, n)
    K = model.K0 * (1 + model.K_x * x / L) * np.maximum(
        model.K_floor, 1 + model.K_T * (T - model.T_ref) / model.T_scale)
    Kd = sp.diags(K)
    Ax = (Kd @ sp.kron(I_n, Dxx.tocsr()) / dx**2 - model.eta * sp.identity(n * n)).tocsc()
    Ay = (Kd @ sp.kron(Dyy.tocsr(), I_n) / dy**2).tocsc()
    edge = np.where(np.tile(np.arange(n), n) == n - 1, K * model.T_right / dx**2, 0.0)
    return Ax, Ay, edge, x, y


def _heating(model, u, x, y):
    """``sum_a b_a(x, y) u_a`` with Gaussians centred at the heater nodes' positions."""
    L, n = model.length, model.n
    cx = model.heater_nodes[:, 0] * L / n
    cy = model.heater_nodes[:, 1] * L / (n - 1)
    b = model.heater_peak * np.exp(-((x[:, None] - cx) ** 2 + (y[:, None] - cy) ** 2) / (2 * model.heater_sigma**2))
    return b @ u


def _reference_steps(model, T, u):
    """One backward-Euler step and one factored Douglas step, both with ``K`` lagged at ``T``."""
    Ax, Ay, edge, x, y = _operators(model, T)
    g = edge + _heating(model, u, x, y)
    I = sp.identity(model.n_x, format="csc")
    dt = model.dt
    T_be = spla.spsolve((I - dt * (Ax + Ay)).tocsc(), T + dt * g)
    rhs = T + dt * g + dt**2 * (Ax @ (Ay @ T))
    T_douglas = spla.spsolve((I - dt * Ay).tocsc(), spla.spsolve((I - dt * Ax).tocsc(), rhs))
    return T_be, T_douglas


def _smooth_field(model):
    """A smooth field in both directions, continuous with the Dirichlet edge, 80..220 F."""
    X, Y, L = model.coords[:, 0], model.coords[:, 1], model.length
    return (150.0 + 40.0 * np.cos(0.5 * np.pi * X / L) * np.cos(np.pi * Y / L)
            - 30.0 * np.cos(1.5 * np.pi * X / L) * np.cos(2.0 * np.pi * Y / L))


@pytest.fixture(scope="module")
def be_study(kernel):
    """One step of the code against BE and factored Douglas: nonlinear K, heaters on, dt halved."""
    n = 10
    u = np.random.default_rng(7).uniform(0.0, 10.0, 9)
    rows = []
    for dt in (0.25, 1 / 32, 1 / 64, 1 / 128, 1 / 256):
        model = Heat2D(n=n, dt=dt)
        T0 = _smooth_field(model)
        T = model.step(T0[None], u[None], 0)[0]
        T_be, T_douglas = _reference_steps(model, T0, u)
        rows.append((np.abs(T - T_douglas).max(), np.abs(T - T_be).max(), np.abs(T - T0).max()))
    return np.array(rows)


def test_step_solves_the_factored_douglas_system(be_study):
    # (I - dt A_x)(I - dt A_y) T^{n+1} = T^n + dt g + dt^2 A_x A_y T^n, to round-off.
    assert be_study[:, 0].max() < 1e-12 * 200


def test_step_differs_from_backward_euler_by_the_splitting_term(be_study):
    # Douglas = BE - dt^2 (I - dt A)^{-1} A_x A_y (T^{n+1} - T^n): O(dt^2) times a change that is
    # itself O(dt), so O(dt^3) per step once dt |lambda| << 1 for the modes the data excites
    # (here below dt ~ 1/32; O(dt^2) over a fixed time, below).
    diff, change = be_study[:, 1], be_study[:, 2]
    np.testing.assert_allclose(np.log2(diff[1:-1] / diff[2:]), 3.0, atol=0.2)
    assert diff[0] < 0.015 * change[0]    # the default dt: 1.2 % of the step's change (0.07 of 5.7 F)
    assert diff[-1] < 1e-5 * change[-1]


def test_trajectory_differs_from_backward_euler_to_second_order_in_dt():
    n, t_final = 8, 2.0
    u = np.random.default_rng(8).uniform(0.0, 10.0, 9)
    diffs = []
    for steps in (16, 32, 64):
        model = Heat2D(n=n, dt=t_final / steps)
        T = T_be = _smooth_field(model)
        for k in range(steps):
            T = model.step(T[None], u[None], k)[0]
            T_be = _reference_steps(model, T_be, u)[0]
        diffs.append(np.abs(T - T_be).max())
    diffs = np.array(diffs)
    np.testing.assert_allclose(np.log2(diffs[:-1] / diffs[1:]), 2.0, atol=0.2)


# --- long-time behaviour and invariants ------------------------------------------------------


def test_no_heaters_no_loss_relaxes_to_the_dirichlet_temperature():
    # Nonlinear K (the floor included: the cold rows), rough data in both directions.
    model = Heat2D(n=12, dt=5.0, eta=0.0)
    rng = np.random.default_rng(1)
    x = np.vstack([model.initial_state(), rng.uniform(50.0, 250.0, model.n_x)])
    x = _run(model, x, np.zeros((2, model.n_u)), 1500)
    np.testing.assert_allclose(x, 150.0, rtol=0, atol=1e-9)


def _assert_no_new_extrema(model, x, steps):
    lo = np.minimum(x.min(axis=1), model.T_right)[:, None]
    hi = np.maximum(x.max(axis=1), model.T_right)[:, None]
    u = np.zeros((x.shape[0], model.n_u))
    for k in range(steps):
        x = model.step(x, u, k)
        assert np.all(x >= lo - 1e-9) and np.all(x <= hi + 1e-9)


def test_maximum_principle_on_rough_data_when_the_steps_are_not_stiff():
    # dt K / dx^2 <= ~1: white noise in [0, 300] F, nonlinear K with its floor.
    model = Heat2D(n=12, eta=0.0)
    rng = np.random.default_rng(2)
    _assert_no_new_extrema(model, rng.uniform(0.0, 300.0, (3, model.n_x)), 100)


def test_maximum_principle_on_heated_fields_at_stiff_steps():
    # dt K / dx^2 ~ 3..6 at n = 40: fields made by the heaters, then the heaters off. (Douglas is
    # not monotone for data rough in both directions at such steps: see the module docstring.)
    model = Heat2D(n=40, eta=0.0)
    rng = np.random.default_rng(3)
    x = _run(model, np.tile(model.initial_state(), (3, 1)), rng.uniform(0.0, 20.0, (3, model.n_u)), 60)
    assert np.ptp(x, axis=1).min() > 30.0  # not a trivially flat field
    _assert_no_new_extrema(model, x, 120)


# --- batching, layout, symmetry ---------------------------------------------------------------


def test_batch_rows_are_bit_identical_to_single_rollouts():
    model = Heat2D(n=9)  # the default nonlinear K, floor included by the cold nodes
    rng = np.random.default_rng(3)
    x = rng.uniform(0.0, 250.0, (7, model.n_x))
    u = rng.uniform(-5.0, 20.0, (7, model.n_u))
    blocked = Heat2D(n=9)
    blocked._BLOCK_UNKNOWNS = 2 * model.n_x  # cut the batch into blocks of 2 rollouts
    for k in range(3):
        batch = model.step(x, u, k)
        assert np.array_equal(batch, blocked.step(x, u, k))
        for b in range(x.shape[0]):
            assert np.array_equal(batch[b], model.step(x[b:b + 1].copy(), u[b:b + 1].copy(), k)[0])
        x = batch


def test_step_does_not_modify_its_arguments():
    model = Heat2D(n=8)
    rng = np.random.default_rng(0)
    x = rng.uniform(90.0, 160.0, (3, model.n_x))
    u = rng.uniform(0.0, 10.0, (3, model.n_u))
    x_copy, u_copy = x.copy(), u.copy()
    model.step(x, u, 0)
    assert np.array_equal(x, x_copy) and np.array_equal(u, u_copy)


@pytest.mark.parametrize("n, per_side", [(21, 3), (20, 2)])
def test_symmetric_heaters_give_a_y_symmetric_field(n, per_side):
    model = Heat2D(n=n, heaters_per_side=per_side)
    iy = model.heater_nodes[:, 1].reshape(per_side, per_side)
    assert np.array_equal(iy, (n - 1) - iy[::-1])  # the default layout is mirror-symmetric
    rng = np.random.default_rng(4)
    u = rng.uniform(0.0, 10.0, (per_side, per_side))
    u = (u + u[::-1]).reshape(1, -1)             # mirrored heaters get equal inputs
    x = _run(model, model.initial_state()[None], u, 40)[0].reshape(n, n)
    assert np.ptp(x) > 10.0
    np.testing.assert_allclose(x, x[::-1], rtol=0, atol=1e-11 * 200)
    assert np.abs(x - x[:, ::-1]).max() > 1.0    # and not symmetric in x (the Dirichlet edge)


def test_coords_and_grid_shape_follow_the_state_index():
    n, L = 9, 0.6
    model = Heat2D(n=n, heater_nodes=[[2, 5]], sensor_nodes=[[2, 5], [7, 1]])
    assert model.grid_shape == (n, n) and model.coords.shape == (n * n, 2)
    grid = model.coords.reshape(n, n, 2)           # rows y, columns x
    np.testing.assert_allclose(grid[..., 0], np.tile(np.arange(n) * L / n, (n, 1)), rtol=0, atol=1e-15)
    np.testing.assert_allclose(grid[..., 1], np.tile(np.arange(n)[:, None] * L / (n - 1), (1, n)), rtol=0, atol=1e-15)
    # The heater centred at node (ix, iy) = (2, 5) heats state 5 n + 2 most, at (x, y) = (2 L/n, 5 L/(n-1)).
    x0 = np.full((1, model.n_x), 150.0)
    rise = model.step(x0, np.ones((1, 1)), 0)[0] - model.step(x0, np.zeros((1, 1)), 0)[0]
    i = int(np.argmax(rise))
    assert i == 5 * n + 2
    np.testing.assert_allclose(model.coords[i], [2 * L / n, 5 * L / (n - 1)])
    assert model.input_names == [f"heater@({2 * L / n:.3f},{5 * L / (n - 1):.3f})m"]
    # Sensors read the same index.
    x = np.arange(model.n_x, dtype=float)[None]
    assert model.observe(x).tolist() == [[5 * n + 2, 1 * n + 7]]
    np.testing.assert_allclose(model.heater_profile(0)[i], model.heater_peak)


def test_default_geometry():
    model = Heat2D()
    assert (model.n_x, model.n_u, model.n_y, model.dt) == (10_000, 9, 9, 0.25)
    assert model.heater_nodes.tolist() == [[a, b] for b in (17, 50, 82) for a in (17, 50, 83)]
    assert model.sensor_nodes.tolist() == model.heater_nodes.tolist()
    assert (model.state_name, model.state_unit, model.input_name, model.coords_unit) == (
        "temperature", "°F", "heater input", "m")
    np.testing.assert_allclose(model.initial_state(), 100.0)
    np.testing.assert_array_equal(model.u_lower, 0.0)
    np.testing.assert_array_equal(model.u_upper, 20.0)
    assert set(model.default_cost()) == {"target", "hold_start", "transient_weight", "hold_weight",
                                         "control_weight", "covariance_weight", "u_lower", "u_upper", "band"}


# --- the fused compiled step against the numpy/LAPACK reference ------------------------------

REL = 1e-12  # compiled (Thomas, no pivoting) against LAPACK (dgtsv, partial pivoting): rounding only
EPS = np.finfo(float).eps


@pytest.fixture(scope="module")
def compiled_only(kernel):
    """For the tests that compare the compiled step with the reference themselves: run them once."""
    if kernel != "numba":
        pytest.skip("compares the numba step with the reference itself: runs under the numba param only")


def _rough_case(seed, n, B, **params):
    model = Heat2D(n=n, **params)
    rng = np.random.default_rng(seed)
    x = rng.uniform(0.0, 300.0, (B, model.n_x))  # cold nodes under the K floor, hot ones on K_T's slope
    u = rng.uniform(-5.0, 20.0, (B, model.n_u))
    return model, x, u


def _kappa(model, x):
    """The sum of bounds on the two sweeps' condition numbers (inf norm, by row dominance):
    ``1 + 4 r_x / (1 + eta dt)`` and ``1 + 4 r_y``, ``r = dt K / dx^2`` at the largest ``K``."""
    r_x = model.dt / model.dx**2 * model.diffusivity(x).max()
    r_y = r_x * model.dx**2 / model.dy**2
    return (1.0 + 4.0 * r_x / (1.0 + model.eta * model.dt)) + (1.0 + 4.0 * r_y)


def _rel_diff(a, b):
    return np.abs(a - b).max() / np.abs(b).max()


@pytest.mark.parametrize("n, B", [(3, 1), (9, 7), (37, 5), (100, 12), (1000, 2)])
@pytest.mark.parametrize("params", [{}, dict(dt=20.0, K_T=2.0), dict(eta=0.0, K_x=0.0, K_T=0.0), dict(dt=1e-3)])
def test_compiled_step_matches_the_lapack_reference(compiled_only, n, B, params):
    # Each step from the same state: over a trajectory of such rough data at stiff steps the
    # scheme itself amplifies rounding (Douglas is not monotone), whichever kernel made it.
    # Measured: <= 0.4 eps kappa (5e-11 at n = 1000 and dt = 20 s, kappa ~ 2e9; 1e-12 at the
    # default dt, kappa ~ 1e6; 0 where dgtsv does not pivot).
    model, x, u = _rough_case(n + B, n, B, **params)
    for k in range(3):
        with tridiag.use_kernel("numba"):
            compiled = model.step(x, u, k)
        with tridiag.use_kernel("lapack"):
            reference = model.step(x, u, k)
        assert _rel_diff(compiled, reference) <= max(REL, 4 * EPS * _kappa(model, x))
        x = reference


@settings(max_examples=30, deadline=None)
@given(n=st.integers(3, 40), B=st.integers(1, 6), seed=st.integers(0, 2**32 - 1),
       dt=st.sampled_from([0.25, 5.0]), rough=st.booleans())
def test_compiled_step_agrees_with_the_reference_on_random_states_and_controls(compiled_only, n, B, seed, dt, rough):
    model = Heat2D(n=n, dt=dt)
    rng = np.random.default_rng(seed)
    x = rng.uniform(0.0, 300.0, (B, model.n_x)) if rough else rng.uniform(100.0, 150.0, (B, 1)) + rng.normal(
        0.0, 1.0, (B, model.n_x))
    u = rng.uniform(-5.0, 20.0, (B, model.n_u))
    compiled = model.step(x, u, 0)
    # The reference's arrays solved by tridiag's compiled Thomas: the same operations, the same bits.
    assert np.array_equal(compiled, model._step_block(x, u, 0))
    with tridiag.use_kernel("lapack"):
        assert _rel_diff(compiled, model.step(x, u, 0)) <= max(REL, 4 * EPS * _kappa(model, x))


@pytest.mark.parametrize("n, B, params", [
    (3, 2, {}),
    (9, 7, dict(heater_nodes=[[2, 5], [7, 1], [2, 1], [7, 7], [0, 0]])),  # several heaters per column
    (40, 3, dict(dt=20.0, K_T=2.0)),
    (100, 5, {}),
    (1000, 1, {}),
])
def test_compiled_step_is_the_reference_system_solved_without_pivoting_bitwise(compiled_only, n, B, params):
    # The fused step builds the reference's coefficients itself (K, A_y T^n with the mirrored
    # rows, the heater sums column by column, the Dirichlet term): the numpy reference with its
    # solves by tridiag's compiled Thomas gives the same bits. This also pins the order of the sums.
    model, x, u = _rough_case(n, n, B, **params)
    for k in range(2):
        compiled = model.step(x, u, k)
        assert np.array_equal(compiled, model._step_block(x, u, k))
        x = compiled


@pytest.mark.parametrize("n, B", [(9, 13), (37, 6), (100, 5)])  # padded blocks of rows: 9 in 12 lanes, 37 in 2 x 20
def test_compiled_step_bits_do_not_depend_on_the_batch(compiled_only, n, B):
    model, x, u = _rough_case(3, n, B)
    perm = np.random.default_rng(0).permutation(B)
    whole = model.step(x, u, 0)
    assert np.array_equal(model.step(x[perm], u[perm], 0), whole[perm])
    for b in (0, B // 2, B - 1):
        assert np.array_equal(model.step(x[b:b + 1], u[b:b + 1], 0)[0], whole[b])
    doubled = model.step(np.vstack([x[::-1], x]), np.vstack([u[::-1], u]), 0)
    assert np.array_equal(doubled[B:], whole) and np.array_equal(doubled[:B], whole[::-1])


def test_step_takes_any_memory_layout_and_an_empty_batch():
    model, x, u = _rough_case(5, 8, 4)
    ref = model.step(x, u, 0)
    assert np.array_equal(model.step(np.asfortranarray(x), np.asfortranarray(u), 0), ref)
    assert np.array_equal(model.step(np.hstack([x, x])[:, :model.n_x], np.hstack([u, u])[:, :model.n_u], 0), ref)
    assert np.array_equal(model.step(x.astype(np.float32), u, 0), model.step(x.astype(np.float32).astype(float), u, 0))
    assert model.step(x[:0], u[:0], 0).shape == (0, model.n_x)


def test_step_rejects_wrong_shapes_before_the_kernel():
    model = Heat2D(n=5)
    with pytest.raises(ModelError, match=r"x \(B, 25\) and u \(B, 9\), got \(2, 25\) and \(2, 8\)"):
        model.step(np.zeros((2, 25)), np.zeros((2, 8)), 0)
    for x, u in (((3, 25), (2, 9)), ((2, 24), (2, 9)), ((25,), (1, 9)), ((1, 5, 5), (1, 9))):
        with pytest.raises(ModelError, match="heat2d: step expects"):
            model.step(np.zeros(x), np.zeros(u), 0)


# --- bad parameters -----------------------------------------------------------------------


@pytest.mark.parametrize(
    "params, key",
    [
        (dict(n=2), "n"),
        (dict(n=True), "n"),
        (dict(n=10.0), "n"),
        (dict(eta=-0.1), "eta"),
        (dict(dt=0.0), "dt"),
        (dict(K0=float("nan")), "K0"),
        (dict(K_x=-2.0), "K_x"),
        (dict(heater_sigma=0.0), "heater_sigma"),
        (dict(heater_peak="hot"), "heater_peak"),
        (dict(n=20, heater_nodes=[[3, 20]]), "heater_nodes"),
        (dict(n=20, heater_nodes=[[-1, 0]]), "heater_nodes"),
        (dict(n=20, heater_nodes=[]), "heater_nodes"),
        (dict(n=20, heater_nodes=[3, 4]), "heater_nodes"),
        (dict(n=20, heater_nodes=[[1.5, 2]]), "heater_nodes"),
        (dict(n=20, heater_nodes=[[1, 2, 3]]), "heater_nodes"),
        (dict(n=20, heater_nodes="[[1, 2]]"), "heater_nodes"),
        (dict(n=20, heater_nodes=[[1, 2]], heaters_per_side=2), "heater_nodes"),
        (dict(n=20, heaters_per_side=0), "heaters_per_side"),
        (dict(n=20, heaters_per_side=21), "heaters_per_side"),
        (dict(n=20, heaters_per_side=2.0), "heaters_per_side"),
        (dict(n=20, sensor_nodes=[[0, 25]]), "sensor_nodes"),
        (dict(n=20, sensor_nodes=[[True, 1]]), "sensor_nodes"),
    ],
)
def test_bad_params_raise_model_error_naming_the_key(params, key):
    with pytest.raises(ModelError, match=rf"model\.params\.{key}\b"):
        Heat2D(**params)
