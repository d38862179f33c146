"""Heat3D against exact discrete eigenmodes, the analytic decay, assembled sparse backward-Euler
and factored-Douglas steps (scipy.sparse), and invariants.

Every test runs on both step kernels (tridiag.KERNELS): the fused compiled step and the
numpy/LAPACK reference. The compiled step is also checked against the reference directly, at the end.
"""

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from soc_cli.errors import ModelError
from soc_cli.models import build_model, tridiag
from soc_cli.models.heat3d import Heat3D

from tests.numerics.kernels import kernel, run as _run  # noqa: F401  (kernel: autouse, every test on both kernels)

CONST_K = dict(K_x=0.0, K_T=0.0)   # K(x, y, z, T) = K0


# --- a separable eigenmode of the discrete Laplacian ---------------------------------------


def _mode(n, length, p, q, s):
    """``cos((p + 1/2) pi x / L) cos(q pi y / L) cos(s pi z / L)`` on the grid ``x_i = i L/n``,
    ``y_j = j L/(n-1)``, ``z_l = l L/(n-1)`` (state ``(l n + j) n + i``) and the exact eigenvalues
    of the three second differences (mirrored ghosts at the insulated faces, zero at ``x = L``)."""
    dx, dy = length / n, length / (n - 1)
    cx = np.cos((p + 0.5) * np.pi * np.arange(n) / n)
    cy = np.cos(q * np.pi * np.arange(n) / (n - 1))
    cz = np.cos(s * np.pi * np.arange(n) / (n - 1))
    phi = cz[:, None, None] * cy[None, :, None] * cx[None, None, :]
    mu = [-4.0 * np.sin((p + 0.5) * np.pi / n / 2) ** 2 / dx**2,
          -4.0 * np.sin(q * np.pi / (n - 1) / 2) ** 2 / dy**2,
          -4.0 * np.sin(s * np.pi / (n - 1) / 2) ** 2 / dy**2]
    return phi.ravel(), mu


def _mode_amplitude_after(n, dt, steps, K0=1.5e-3, p=1, q=2, s=1, amp=10.0):
    model = Heat3D(n=n, dt=dt, K0=K0, eta=0.0, **CONST_K)
    phi, mu = _mode(n, model.length, p, q, s)
    T = _run(model, (model.T_right + amp * phi)[None], np.zeros((1, model.n_u)), steps)[0]
    dev = T - model.T_right
    a = dev @ phi / (phi @ phi)
    return a / amp, np.abs(dev - a * phi).max(), [K0 * m for m in mu]


def test_one_step_multiplies_the_mode_by_the_douglas_factor():
    # 3-D Douglas in Fourier space: G = 1 + dt (l_x + l_y + l_z) / ((1 - dt l_x)(1 - dt l_y)(1 - dt l_z));
    # the mode is an eigenvector of all three sweeps, so it stays itself, scaled by exactly G.
    for n, dt in ((8, 0.25), (16, 2.0)):
        g, shape_error, lam = _mode_amplitude_after(n, dt, 1)
        G = 1 + dt * sum(lam) / np.prod([1 - dt * m for m in lam])
        assert 0 < G < 1
        assert shape_error < 1e-12 * 150
        assert abs(g - G) < 1e-13


def test_douglas_factor_lies_in_0_1_for_any_stiffness():
    # The claim the module docstring rests its stability on, over a^3 = 10^-3 .. 10^6 per direction.
    a = np.logspace(-3, 6, 40)
    ax, ay, az = np.meshgrid(a, a, a, indexing="ij")
    G = 1 - (ax + ay + az) / ((1 + ax) * (1 + ay) * (1 + az))
    assert G.min() > 0 and G.max() <= 1


def test_mode_decay_is_first_order_in_dt_against_the_semi_discrete_solution():
    n, t_final = 8, 10.0
    errors = []
    for steps in (20, 40, 80, 160):
        g, _, lam = _mode_amplitude_after(n, t_final / steps, steps)
        errors.append(abs(g - np.exp(sum(lam) * t_final)))
    errors = np.array(errors)
    np.testing.assert_allclose(np.log2(errors[:-1] / errors[1:]), 1.0, atol=0.07)
    # G = 1 + s + s^2 + O(dt^3) with s = dt (l_x + l_y + l_z), as backward Euler's 1/(1 - s): the
    # leading error is BE's, t dt lambda^2 / 2 exp(lambda t).
    lam = sum(lam)
    leading = t_final * (t_final / 160) * lam**2 / 2 * np.exp(lam * t_final)
    np.testing.assert_allclose(errors[-1], leading, rtol=0.06)


def test_mode_decay_rate_converges_to_the_analytic_rate_to_second_order_in_space():
    # dT/dt = K0 (T_xx + T_yy + T_zz) with this mode decays at K0 pi^2 ((p + 1/2)^2 + q^2 + s^2) / L^2.
    K0, p, q, s, L, dt = 1.5e-3, 1, 2, 1, 0.6, 1e-4   # a tiny dt: the time error (~dt rate^2) is negligible
    exact = K0 * np.pi**2 * ((p + 0.5) ** 2 + q**2 + s**2) / L**2
    errors = np.array([abs(-np.log(_mode_amplitude_after(n, dt, 1, K0, p, q, s)[0]) / dt - exact)
                       for n in (8, 16, 32)])
    np.testing.assert_allclose(np.log2(errors[:-1] / errors[1:]), 2.0, atol=0.2)
    # the discrete eigenvalues' relative error is ~(k h)^2 / 12 per direction: 2.6e-3 at n = 32
    assert errors[-1] < 3e-3 * exact


# --- against the assembled backward-Euler and factored-Douglas systems ----------------------


def _operators(model, T):
    """Sparse ``A_x = K D_xx - eta``, ``A_y = K D_yy``, ``A_z = K D_zz`` (``K`` at ``T``) and the
    constant part of the Dirichlet face, assembled from the PDE on the grid (state
    ``(l n + j) n + i``), not from the code."""
    n, L = model.n, model.length
    dx, dy = L / n, L / (n - 1)

    def second_difference(mirror_end):
        D = sp.diags([np.ones(n - 1), -2.0 * np.ones(n), np.ones(n - 1)], [-1, 0, 1]).tolil()
        D[0, 1] = 2.0                      # ghost node at the insulated face 0
        if mirror_end:
            D[n - 1, n - 2] = 2.0          # and at the face L
        return D.tocsr()

    I_n = sp.identity(n)
    i = np.tile(np.arange(n), n * n)
    j = np.tile(np.repeat(np.arange(n), n), n)
    l = np.repeat(np.arange(n), n * n)
    x, y, z = i * dx, j * dy, l * dy
    K = model.K0 * (1 + model.K_x * x / L) * np.maximum(
        model.K_floor, 1 + model.K_T * (T - model.T_ref) / model.T_scale)
    Kd = sp.diags(K)
    Ax = (Kd @ sp.kron(I_n, sp.kron(I_n, second_difference(False))) / dx**2 - model.eta * sp.identity(n**3)).tocsc()
    Ay = (Kd @ sp.kron(I_n, sp.kron(second_difference(True), I_n)) / dy**2).tocsc()
    Az = (Kd @ sp.kron(second_difference(True), sp.kron(I_n, I_n)) / dy**2).tocsc()
    edge = np.where(i == n - 1, K * model.T_right / dx**2, 0.0)
    return Ax, Ay, Az, edge, (x, y, z)


def _heating(model, u, xyz):
    """``sum_a b_a(x, y, z) u_a`` with Gaussians centred at the heater nodes' positions."""
    L, n = model.length, model.n
    centres = model.heater_nodes * np.array([L / n, L / (n - 1), L / (n - 1)])
    r2 = sum((c[:, None] - centres[:, d]) ** 2 for d, c in enumerate(xyz))
    return model.heater_peak * np.exp(-r2 / (2 * model.heater_sigma**2)) @ u


def _reference_steps(model, T, u):
    """One backward-Euler step and one factored Douglas step, both with ``K`` lagged at ``T``:
    ``(I - dt A_x)(I - dt A_y)(I - dt A_z) (T' - T) = dt (A T + g)``."""
    Ax, Ay, Az, edge, xyz = _operators(model, T)
    g = edge + _heating(model, u, xyz)
    I = sp.identity(model.n_x, format="csc")
    dt = model.dt
    A = Ax + Ay + Az
    T_be = spla.spsolve((I - dt * A).tocsc(), T + dt * g)
    delta = dt * (A @ T + g)
    for Ad in (Ax, Ay, Az):
        delta = spla.spsolve((I - dt * Ad).tocsc(), delta)
    return T_be, T + delta


def _smooth_field(model):
    """A smooth field in all directions, continuous with the Dirichlet face, ~80..220 F."""
    X, Y, Z = (model.coords[:, d] / model.length for d in range(3))
    return (150.0 + 40.0 * np.cos(0.5 * np.pi * X) * np.cos(np.pi * Y) * np.cos(np.pi * Z)
            - 30.0 * np.cos(1.5 * np.pi * X) * np.cos(2.0 * np.pi * Y) + 10.0 * np.cos(0.5 * np.pi * X) * np.cos(2 * np.pi * Z))


@pytest.fixture(scope="module")
def be_study(kernel):
    """One step of the code against BE and factored Douglas: nonlinear K, heaters on, dt halved."""
    n = 7
    u = np.random.default_rng(7).uniform(0.0, 10.0, 8)
    rows = []
    for dt in (0.25, 1 / 32, 1 / 64, 1 / 128, 1 / 256):
        model = Heat3D(n=n, dt=dt)
        T0 = _smooth_field(model)
        T = model.step(T0[None], u[None], 0)[0]
        T_be, T_douglas = _reference_steps(model, T0, u)
        rows.append((np.abs(T - T_douglas).max(), np.abs(T - T_be).max(), np.abs(T - T0).max()))
    return np.array(rows)


def test_step_solves_the_factored_douglas_system(be_study):
    assert be_study[:, 0].max() < 1e-12 * 200


def test_step_differs_from_backward_euler_by_the_splitting_terms(be_study):
    # Douglas = BE plus O(dt^2) A_a A_b times the step's change (itself O(dt)): O(dt^3) per step
    # once dt |lambda| << 1 for the modes the data excites.
    diff, change = be_study[:, 1], be_study[:, 2]
    np.testing.assert_allclose(np.log2(diff[1:-1] / diff[2:]), 3.0, atol=0.2)
    assert diff[0] < 0.02 * change[0]      # the default dt: within 2 % of the step's change
    assert diff[-1] < 1e-5 * change[-1]


def test_trajectory_differs_from_backward_euler_to_second_order_in_dt():
    n, t_final = 6, 2.0
    u = np.random.default_rng(8).uniform(0.0, 10.0, 8)
    diffs = []
    for steps in (16, 32, 64):
        model = Heat3D(n=n, dt=t_final / steps)
        T = T_be = _smooth_field(model)
        for k in range(steps):
            T = model.step(T[None], u[None], k)[0]
            T_be = _reference_steps(model, T_be, u)[0]
        diffs.append(np.abs(T - T_be).max())
    diffs = np.array(diffs)
    np.testing.assert_allclose(np.log2(diffs[:-1] / diffs[1:]), 2.0, atol=0.2)


def test_steady_state_is_the_semi_discrete_one():
    # A fixed point of Douglas solves A T + g = 0 exactly (no splitting error in steady states):
    # march at a stiff dt, compare with the sparse solve of the semi-discrete problem (K frozen at
    # the limit, K_T = 0 makes the problem linear).
    model = Heat3D(n=7, dt=4.0, K_T=0.0)
    u = np.random.default_rng(9).uniform(0.0, 5.0, 8)
    T = _run(model, model.initial_state()[None], u[None], 600)[0]
    Ax, Ay, Az, edge, xyz = _operators(model, T)
    T_exact = spla.spsolve((Ax + Ay + Az).tocsc(), -(edge + _heating(model, u, xyz)))
    assert np.ptp(T_exact) > 10.0
    np.testing.assert_allclose(T, T_exact, rtol=0, atol=1e-9)


# --- long-time behaviour and invariants ------------------------------------------------------


def test_no_heaters_no_loss_relaxes_to_the_dirichlet_temperature():
    # Nonlinear K (the floor included: the cold nodes), rough data in all directions, stiff steps.
    model = Heat3D(n=8, dt=5.0, eta=0.0)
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
    # dt K / dx^2 <= ~0.5: white noise in [0, 300] F, nonlinear K with its floor.
    model = Heat3D(n=8, eta=0.0)
    rng = np.random.default_rng(2)
    _assert_no_new_extrema(model, rng.uniform(0.0, 300.0, (3, model.n_x)), 100)


def test_maximum_principle_on_heated_fields_at_stiff_steps():
    # dt K / dx^2 ~ 2..5 at n = 20, dt = 1 s: fields made by the heaters, then the heaters off.
    model = Heat3D(n=20, dt=1.0, eta=0.0)
    rng = np.random.default_rng(3)
    x = _run(model, np.tile(model.initial_state(), (2, 1)), rng.uniform(0.0, 20.0, (2, model.n_u)), 15)
    assert np.ptp(x, axis=1).min() > 30.0  # not a trivially flat field
    _assert_no_new_extrema(model, x, 30)


# --- batching, layout, symmetry ---------------------------------------------------------------


def test_batch_rows_are_bit_identical_to_single_rollouts():
    model = Heat3D(n=7)  # the default nonlinear K, floor included by the cold nodes
    rng = np.random.default_rng(3)
    x = rng.uniform(0.0, 250.0, (5, model.n_x))
    u = rng.uniform(-5.0, 20.0, (5, model.n_u))
    blocked = Heat3D(n=7)
    blocked._BLOCK_UNKNOWNS = 2 * model.n_x  # the reference cuts the batch into blocks of 2 rollouts
    for k in range(3):
        batch = model.step(x, u, k)
        assert np.array_equal(batch, blocked.step(x, u, k))
        for b in range(x.shape[0]):
            assert np.array_equal(batch[b], model.step(x[b:b + 1].copy(), u[b:b + 1].copy(), k)[0])
        x = batch


def test_step_does_not_modify_its_arguments():
    model = Heat3D(n=6)
    rng = np.random.default_rng(0)
    x = rng.uniform(90.0, 160.0, (3, model.n_x))
    u = rng.uniform(0.0, 10.0, (3, model.n_u))
    x_copy, u_copy = x.copy(), u.copy()
    model.step(x, u, 0)
    assert np.array_equal(x, x_copy) and np.array_equal(u, u_copy)


@pytest.mark.parametrize("n, per_side", [(11, 3), (10, 2)])
def test_symmetric_heaters_give_a_field_symmetric_in_y_and_z(n, per_side):
    model = Heat3D(n=n, heaters_per_side=per_side)
    nodes = model.heater_nodes.reshape(per_side, per_side, per_side, 3)     # [az, ay, ax]
    assert np.array_equal(nodes[..., 1], (n - 1) - nodes[:, ::-1, :, 1])     # the layout mirrors in y
    assert np.array_equal(nodes[..., 2], (n - 1) - nodes[::-1, :, :, 2])     # and in z
    rng = np.random.default_rng(4)
    u = rng.uniform(0.0, 10.0, (per_side,) * 3)
    u = (u + u[::-1] + u[:, ::-1] + u[::-1, ::-1]).reshape(1, -1)   # mirrored heaters in y and z: equal inputs
    x = _run(model, model.initial_state()[None], u, 20)[0].reshape(n, n, n)
    assert np.ptp(x) > 10.0
    tol = 1e-11 * 200
    np.testing.assert_allclose(x, x[:, ::-1], rtol=0, atol=tol)
    np.testing.assert_allclose(x, x[::-1], rtol=0, atol=tol)
    assert np.abs(x - x[:, :, ::-1]).max() > 1.0    # and not symmetric in x (the Dirichlet face)


@pytest.mark.parametrize("K_T, symmetric", [(0.0, True), (0.6, False)])
def test_exchanging_y_and_z_is_a_symmetry_only_where_the_sweeps_commute(K_T, symmetric):
    # A_y = K D_yy and A_z = K D_zz commute when K depends on x alone (K_T = 0): then the order
    # of the y and z sweeps does not matter and the field is symmetric under y <-> z. With K(T)
    # they do not, and the splitting terms dt^2 A_y A_z break the symmetry at O(dt^2) (~1e-5).
    n = 9
    model = Heat3D(n=n, K_T=K_T)
    u = np.random.default_rng(5).uniform(0.0, 10.0, (2, 2, 2))
    u = (u + u.transpose(1, 0, 2)).reshape(1, -1)          # heaters exchanged y <-> z get equal inputs
    x = _run(model, model.initial_state()[None], u, 20)[0].reshape(n, n, n)
    gap = np.abs(x - x.transpose(1, 0, 2)).max()
    assert np.ptp(x) > 10.0
    if symmetric:
        assert gap < 1e-11 * 200
    else:
        assert 1e-6 < gap / np.abs(x).max() < 1e-3


def test_coords_and_grid_shape_follow_the_state_index():
    n, L = 7, 0.6
    model = Heat3D(n=n, heater_nodes=[[2, 5, 1]], sensor_nodes=[[2, 5, 1], [6, 0, 3]])
    assert model.grid_shape == (n, n, n) and model.coords.shape == (n**3, 3)
    grid = model.coords.reshape(n, n, n, 3)           # [z, y, x]
    ar = np.arange(n)
    np.testing.assert_allclose(grid[..., 0], np.broadcast_to(ar * L / n, (n, n, n)), rtol=0, atol=1e-15)
    np.testing.assert_allclose(grid[..., 1], np.broadcast_to(ar[:, None] * L / (n - 1), (n, n, n)), rtol=0, atol=1e-15)
    np.testing.assert_allclose(grid[..., 2], np.broadcast_to(ar[:, None, None] * L / (n - 1), (n, n, n)), rtol=0,
                               atol=1e-15)
    # The heater centred at node (ix, iy, iz) = (2, 5, 1) heats state (1 n + 5) n + 2 most.
    x0 = np.full((1, model.n_x), 150.0)
    rise = model.step(x0, np.ones((1, 1)), 0)[0] - model.step(x0, np.zeros((1, 1)), 0)[0]
    i = int(np.argmax(rise))
    assert i == (1 * n + 5) * n + 2
    np.testing.assert_allclose(model.coords[i], [2 * L / n, 5 * L / (n - 1), 1 * L / (n - 1)])
    assert model.input_names == [f"heater@({2 * L / n:.3f},{5 * L / (n - 1):.3f},{L / (n - 1):.3f})m"]
    x = np.arange(model.n_x, dtype=float)[None]
    assert model.observe(x).tolist() == [[(1 * n + 5) * n + 2, (3 * n + 0) * n + 6]]
    np.testing.assert_allclose(model.heater_profile(0)[i], model.heater_peak)


def test_default_geometry_and_heating():
    model = Heat3D()
    assert (model.n_x, model.n_u, model.n_y, model.dt) == (8_000, 8, 8, 0.25)
    assert model.heater_nodes.tolist() == [[a, b, c] for c in (5, 14) for b in (5, 14) for a in (5, 15)]
    assert model.sensor_nodes.tolist() == model.heater_nodes.tolist()
    assert (model.state_name, model.state_unit, model.input_name, model.coords_unit) == (
        "temperature", "°F", "heater input", "m")
    np.testing.assert_allclose(model.initial_state(), 100.0)
    np.testing.assert_array_equal(model.u_lower, 0.0)
    np.testing.assert_array_equal(model.u_upper, 20.0)
    assert set(model.default_cost()) == {"target", "hold_start", "transient_weight", "hold_weight",
                                         "control_weight", "covariance_weight", "u_lower", "u_upper", "band"}
    # The docstring's ~1.8 F/s of cube-mean heating per unit input: the grid mean of the profiles
    # against the Gaussians integrated over the cube (erf), to the grid's quadrature error.
    from scipy.special import erf
    L, sig = model.length, model.heater_sigma
    centres = model.heater_nodes * np.array([L / 20, L / 19, L / 19])
    integral = np.prod(sig * np.sqrt(np.pi / 2) * (erf((L - centres) / (sig * np.sqrt(2)))
                                                   + erf(centres / (sig * np.sqrt(2)))), axis=1)
    exact = model.heater_peak * integral.sum() / L**3
    # trapezoid weights on the grid: y and z have nodes on both faces, x on x = 0 only (x = L,
    # the Dirichlet plane, is not a state; its half weight is left out: ~2 % here)
    w_yz = np.full(20, L / 19)
    w_yz[[0, -1]] /= 2
    w_x = np.full(20, L / 20)
    w_x[0] /= 2
    weights = (w_yz[:, None, None] * w_yz[None, :, None] * w_x[None, None, :]).ravel() / L**3
    rate = sum(model.heater_profile(a) @ weights for a in range(model.n_u))
    assert 1.7 < exact < 1.9
    np.testing.assert_allclose(rate, exact, rtol=0.025)


def test_is_a_built_in_with_its_metadata():
    model = build_model({"name": "heat3d", "params": {"n": 5}})
    assert model.label == "heat3d" and model.n_x == 125 and model.grid_shape == (5, 5, 5)
    assert model.coords.shape == (125, 3) and model.coords_unit == "m"


# --- the fused compiled step against the numpy/LAPACK reference ------------------------------

REL = 1e-12
EPS = np.finfo(float).eps


@pytest.fixture(scope="module")
def compiled_only(kernel):
    if kernel != "numba":
        pytest.skip("compares the numba step with the reference itself: runs under the numba param only")


def _rough_case(seed, n, B, **params):
    model = Heat3D(n=n, **params)
    rng = np.random.default_rng(seed)
    x = rng.uniform(0.0, 300.0, (B, model.n_x))  # cold nodes under the K floor, hot ones on K_T's slope
    u = rng.uniform(-5.0, 20.0, (B, model.n_u))
    return model, x, u


def _kappa(model, x):
    """Bounds on the three sweeps' condition numbers (inf norm, by row dominance), summed."""
    r_x = model.dt / model.dx**2 * model.diffusivity(x).max()
    r_y = r_x * model.dx**2 / model.dy**2
    return (1.0 + 4.0 * r_x / (1.0 + model.eta * model.dt)) + 2 * (1.0 + 4.0 * r_y)


def _rel_diff(a, b):
    return np.abs(a - b).max() / np.abs(b).max()


@pytest.mark.parametrize("n, B", [(3, 1), (7, 5), (23, 2), (60, 1)])
@pytest.mark.parametrize("params", [{}, dict(dt=20.0, K_T=2.0), dict(eta=0.0, K_x=0.0, K_T=0.0), dict(dt=1e-3)])
def test_compiled_step_matches_the_lapack_reference(compiled_only, n, B, params):
    model, x, u = _rough_case(n + B, n, B, **params)
    for k in range(2):
        with tridiag.use_kernel("numba"):
            compiled = model.step(x, u, k)
        with tridiag.use_kernel("lapack"):
            reference = model.step(x, u, k)
        assert _rel_diff(compiled, reference) <= max(REL, 4 * EPS * _kappa(model, x))
        x = reference


@pytest.mark.parametrize("n, B, params", [
    (3, 2, {}),
    (7, 4, dict(heater_nodes=[[2, 5, 1], [6, 1, 0], [2, 1, 6], [6, 6, 6], [0, 0, 0]])),  # several per column
    (12, 3, dict(dt=20.0, K_T=2.0)),
    (30, 2, {}),
    (41, 1, dict(heaters_per_side=3)),
])
def test_compiled_step_is_the_reference_system_solved_without_pivoting_bitwise(compiled_only, n, B, params):
    # The fused step builds the reference's coefficients itself: the numpy reference with its
    # solves by tridiag's compiled Thomas gives the same bits (this also pins the order of the sums).
    model, x, u = _rough_case(n, n, B, **params)
    for k in range(2):
        compiled = model.step(x, u, k)
        assert np.array_equal(compiled, model._step_block(x, u, k))
        x = compiled


@pytest.mark.parametrize("n, B", [(9, 7), (27, 3)])  # padded blocks of rows: 9 in 12 lanes, 27 in 2 x 16
def test_compiled_step_bits_do_not_depend_on_the_batch(compiled_only, n, B):
    model, x, u = _rough_case(3, n, B)
    perm = np.random.default_rng(0).permutation(B)
    whole = model.step(x, u, 0)
    assert np.array_equal(model.step(x[perm], u[perm], 0), whole[perm])
    for b in (0, B // 2, B - 1):
        assert np.array_equal(model.step(x[b:b + 1], u[b:b + 1], 0)[0], whole[b])
    doubled = model.step(np.vstack([x[::-1], x]), np.vstack([u[::-1], u]), 0)
    assert np.array_equal(doubled[B:], whole) and np.array_equal(doubled[:B], whole[::-1])


@pytest.mark.parametrize("n, B, params", [(3, 2, {}), (8, 3, dict(heaters_per_side=3)), (17, 2, dict(dt=20.0))])
def test_compiled_step_writes_its_workspace_before_reading_it(compiled_only, n, B, params):
    # Workspace filled with nan (or huge numbers) instead of np.empty's leftovers: the same bits.
    model, x, u = _rough_case(n + 1, n, B, **params)
    clean = model.step(x, u, 0)
    for fill in (np.nan, 1e300):
        model._workspace = lambda shape, fill=fill: np.full(shape, fill)
        assert np.array_equal(model.step(x, u, 0), clean)
    assert np.isfinite(clean).all()


def test_step_takes_any_memory_layout_and_an_empty_batch():
    model, x, u = _rough_case(5, 6, 4)
    ref = model.step(x, u, 0)
    assert np.array_equal(model.step(np.asfortranarray(x), np.asfortranarray(u), 0), ref)
    assert np.array_equal(model.step(np.hstack([x, x])[:, :model.n_x], np.hstack([u, u])[:, :model.n_u], 0), ref)
    assert model.step(x[:0], u[:0], 0).shape == (0, model.n_x)


def test_step_rejects_wrong_shapes_before_the_kernel():
    model = Heat3D(n=4)
    with pytest.raises(ModelError, match=r"x \(B, 64\) and u \(B, 8\), got \(2, 64\) and \(2, 7\)"):
        model.step(np.zeros((2, 64)), np.zeros((2, 7)), 0)
    for x, u in (((3, 64), (2, 8)), ((2, 63), (2, 8)), ((64,), (1, 8)), ((1, 4, 4, 4), (1, 8))):
        with pytest.raises(ModelError, match="heat3d: step expects"):
            model.step(np.zeros(x), np.zeros(u), 0)


# --- bad parameters -----------------------------------------------------------------------


@pytest.mark.parametrize(
    "params, key",
    [
        (dict(n=2), "n"),
        (dict(n=True), "n"),
        (dict(eta=-0.1), "eta"),
        (dict(dt=0.0), "dt"),
        (dict(K_x=-2.0), "K_x"),
        (dict(heater_sigma=0.0), "heater_sigma"),
        (dict(n=10, heater_nodes=[[3, 10, 0]]), "heater_nodes"),
        (dict(n=10, heater_nodes=[[-1, 0, 0]]), "heater_nodes"),
        (dict(n=10, heater_nodes=[]), "heater_nodes"),
        (dict(n=10, heater_nodes=[[1, 2]]), "heater_nodes"),
        (dict(n=10, heater_nodes=[[1.5, 2, 0]]), "heater_nodes"),
        (dict(n=10, heater_nodes="[[1, 2, 3]]"), "heater_nodes"),
        (dict(n=10, heater_nodes=[[1, 2, 3]], heaters_per_side=2), "heater_nodes"),
        (dict(n=10, heaters_per_side=0), "heaters_per_side"),
        (dict(n=10, heaters_per_side=11), "heaters_per_side"),
        (dict(n=10, sensor_nodes=[[0, 0, 10]]), "sensor_nodes"),
        (dict(n=10, sensor_nodes=[[True, 1, 1]]), "sensor_nodes"),
    ],
)
def test_bad_params_raise_model_error_naming_the_key(params, key):
    with pytest.raises(ModelError, match=rf"model\.params\.{key}\b"):
        Heat3D(**params)
