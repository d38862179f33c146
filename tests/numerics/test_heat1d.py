"""Heat1D against analytic steady states, the exact semi-discrete solution and discrete invariants.

Every test runs on both step kernels (tridiag.KERNELS): the compiled sweep and the LAPACK reference.
"""

import numpy as np
import pytest
from scipy.linalg import expm

from soc_cli.errors import ModelError
from soc_cli.models.heat1d import Heat1D

# Constant diffusivity: K(x, T) = K0.
CONST_K = dict(K_x=0.0, K_T=0.0)


from tests.numerics.kernels import kernel, run as _run  # noqa: F401  (kernel: autouse, every test on both kernels)


def _semi_discrete(n, length, K0, eta, T_right, heater_profile):
    """``dT/dt = -M T + c0 + H u`` of the method of lines, written from the PDE, not the code.

    Second differences on ``x_i = i L / n``, ghost node ``T_{-1} = T_1`` at ``x = 0`` and the
    Dirichlet value ``T_right`` at ``x_n = L``.
    """
    dx = length / n
    D = np.zeros((n, n))
    for i in range(n):
        D[i, i] = -2.0
        if i > 0:
            D[i, i - 1] = 1.0
        if i < n - 1:
            D[i, i + 1] = 1.0
    D[0, 1] = 2.0
    M = -(K0 / dx**2) * D + eta * np.eye(n)
    c0 = np.zeros(n)
    c0[-1] = K0 / dx**2 * T_right
    return M, c0, heater_profile


# --- long-time behaviour ------------------------------------------------------------------


def test_constant_K_no_loss_no_input_relaxes_to_boundary_temperature():
    model = Heat1D(n=20, dt=10.0, eta=0.0, **CONST_K)
    x = np.stack([model.initial_state(), np.linspace(0.0, 300.0, 20)])
    x = _run(model, x, np.zeros((2, model.n_u)), 600)
    np.testing.assert_allclose(x, 150.0, rtol=0, atol=1e-9)


def _steady_state_error(n, K0=1.0e-3, eta=0.01, length=0.6, T_right=150.0):
    # Backward Euler is unconditionally stable: a huge dt reaches the steady state in a few steps
    # (each step shrinks the distance to it by at least 1 / (1 + eta dt)).
    model = Heat1D(n=n, length=length, dt=1.0e6, eta=eta, K0=K0, T_right=T_right, **CONST_K)
    T = _run(model, model.initial_state()[None], np.zeros((1, model.n_u)), 6)[0]
    a = np.sqrt(eta / K0)
    exact = T_right * np.cosh(a * model.coords) / np.cosh(a * length)
    return np.abs(T - exact).max()


def test_steady_state_with_loss_matches_cosh_profile_to_second_order():
    errors = np.array([_steady_state_error(n) for n in (10, 20, 40, 80)])
    ratios = errors[:-1] / errors[1:]
    assert errors[-1] < 0.05  # F, against a profile that spans ~50 F
    np.testing.assert_allclose(ratios, 4.0, rtol=0.1)


# --- time accuracy ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def dt_study(kernel):
    """Backward Euler on a fixed grid against the exact solution of the semi-discrete linear ODE."""
    n, length, K0, eta, t_final = 16, 0.6, 1.0e-3, 0.02, 4.0
    u = np.array([[1.0, -0.5, 0.3, 2.0, 0.7]])
    ref = Heat1D(n=n, length=length, K0=K0, eta=eta, **CONST_K)
    M, c0, H = _semi_discrete(n, length, K0, eta, ref.T_right, ref.heater_profile)
    c = c0 + H @ u[0]
    T0 = ref.initial_state()
    T_ss = np.linalg.solve(M, c)
    exact = T_ss + expm(-M * t_final) @ (T0 - T_ss)
    errors = []
    for steps in (20, 40, 80, 160):
        model = Heat1D(n=n, length=length, K0=K0, eta=eta, dt=t_final / steps, **CONST_K)
        T = _run(model, T0[None], u, steps)[0]
        errors.append(np.abs(T - exact).max())
    return np.array(errors), np.abs(exact - T0).max()


def test_backward_euler_is_first_order_in_dt(dt_study):
    errors, change = dt_study
    orders = np.log2(errors[:-1] / errors[1:])
    np.testing.assert_allclose(orders, 1.0, atol=0.1)
    assert errors[-1] < 1e-2 * change  # and the error is small against what happened


# --- batching and structure ---------------------------------------------------------------


def test_batch_rows_are_bit_identical_to_single_rollouts():
    model = Heat1D(n=25)  # the default nonlinear K, floor included by the cold rows
    rng = np.random.default_rng(3)
    x = rng.uniform(0.0, 250.0, (6, model.n))
    u = rng.uniform(-5.0, 20.0, (6, model.n_u))
    for k in range(3):
        batch = model.step(x, u, k)
        for b in range(x.shape[0]):
            assert np.array_equal(batch[b], model.step(x[b:b + 1].copy(), u[b:b + 1].copy(), k)[0])
        x = batch


def test_step_does_not_modify_its_arguments():
    model = Heat1D(n=12)
    rng = np.random.default_rng(0)
    x = rng.uniform(90.0, 160.0, (3, 12))
    u = rng.uniform(0.0, 10.0, (3, model.n_u))
    x_copy, u_copy = x.copy(), u.copy()
    model.step(x, u, 0)
    assert np.array_equal(x, x_copy) and np.array_equal(u, u_copy)


def test_constant_K_step_is_affine_in_state_and_input():
    model = Heat1D(n=30, eta=0.01, **CONST_K)
    rng = np.random.default_rng(5)
    x, x0 = rng.uniform(80.0, 200.0, (2, 1, 30))
    u, u0 = rng.uniform(-3.0, 10.0, (2, 1, model.n_u))
    a = rng.standard_normal((1, 30))
    b = rng.standard_normal((1, model.n_u))
    d1 = model.step(x + a, u + b, 0) - model.step(x, u, 0)
    d2 = model.step(x0 + a, u0 + b, 0) - model.step(x0, u0, 0)
    np.testing.assert_allclose(d1, d2, rtol=0, atol=1e-11 * 200)
    # and it is not trivially so: the increment is the solve of the perturbation
    assert np.abs(d1).max() > 1e-3


def test_one_step_solves_the_backward_euler_system():
    # Nonlinear K, lagged: (I/dt + eta + K(x_old) * (-D/dx^2)) T_new = x_old/dt + H u + boundary.
    model = Heat1D(n=15, dt=0.7)
    rng = np.random.default_rng(11)
    x = rng.uniform(60.0, 220.0, 15)
    u = rng.uniform(0.0, 10.0, model.n_u)
    T = model.step(x[None], u[None], 0)[0]
    K = 1.5e-3 * (1 + 0.5 * model.coords / 0.6) * np.maximum(0.2, 1 + 0.6 * (x - 100.0) / 50.0)
    dx = 0.6 / 15
    Tpad = np.concatenate([[T[1]], T, [150.0]])  # ghost node and Dirichlet node
    lap = (Tpad[:-2] - 2 * Tpad[1:-1] + Tpad[2:]) / dx**2
    residual = (T - x) / 0.7 - (K * lap - 0.005 * T + model.heater_profile @ u)
    assert np.abs(residual).max() < 1e-9 * 220 / 0.7


def test_maximum_principle_without_input_or_loss():
    model = Heat1D(n=40, dt=2.0, eta=0.0)  # nonlinear K (including the floor for cold nodes)
    rng = np.random.default_rng(2)
    x = rng.uniform(0.0, 300.0, (4, 40))
    lo = np.minimum(x.min(axis=1), 150.0)[:, None]
    hi = np.maximum(x.max(axis=1), 150.0)[:, None]
    u = np.zeros((4, model.n_u))
    for k in range(200):
        x = model.step(x, u, k)
        assert np.all(x >= lo - 1e-9) and np.all(x <= hi + 1e-9)


def test_default_geometry_matches_the_paper():
    model = Heat1D()
    assert (model.n_x, model.n_u, model.n_y, model.dt) == (100, 5, 5, 0.25)
    np.testing.assert_allclose(model.coords, np.arange(100) * 0.006)
    assert model.heater_nodes.tolist() == [10, 30, 50, 70, 90]
    assert model.sensor_nodes.tolist() == [10, 30, 50, 70, 90]
    np.testing.assert_allclose(model.heater_profile[[10, 30, 50, 70, 90], range(5)], 4.0)
    np.testing.assert_allclose(model.initial_state(), 100.0)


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
        (dict(n=20, heater_nodes=[3, 20]), "heater_nodes"),
        (dict(n=20, heater_nodes=[-1]), "heater_nodes"),
        (dict(n=20, heater_nodes=[]), "heater_nodes"),
        (dict(n=20, sensor_nodes=[25]), "sensor_nodes"),
        (dict(K_x=-2.0), "K_x"),
    ],
)
def test_bad_params_raise_model_error_naming_the_key(params, key):
    with pytest.raises(ModelError, match=rf"model\.params\.{key}\b"):
        Heat1D(**params)
