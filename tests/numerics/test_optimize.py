"""Knot basis, finite-difference gradient and optimizers against a linear-quadratic problem."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import lsq_linear

from soc_cli.numerics.planning.optimize import KnotBasis, Objective, gradient_descent, lbfgsb

N, N_U = 12, 2


class Quadratic:
    """``J(U) = ||G vec(U) - t||^2 + lam ||U||^2`` as a batched black-box ``evaluate``.

    Checks the caller's start promise (``U[c, :start[c]] == U[0, :start[c]]``) and records the
    model steps it reports (``N - start[c]`` per candidate, as the EnKF would count them).
    """

    def __init__(self, seed=0, lam=0.1, n_rows=8):
        rng = np.random.default_rng(seed)
        self.G = rng.standard_normal((n_rows, N * N_U)) / np.sqrt(N)
        self.t = rng.standard_normal(n_rows) * 3.0
        self.lam = lam
        self.reported = []

    def __call__(self, U, start):
        assert U.ndim == 3 and U.shape[1:] == (N, N_U) and start.shape == (U.shape[0],)
        assert start[0] == 0 and np.all(np.diff(start) >= 0)
        for c, s in enumerate(start):
            assert np.array_equal(U[c, :s], U[0, :s]), "a candidate differs before its start"
        flat = U.reshape(U.shape[0], -1)
        r = flat @ self.G.T - self.t
        cost = np.sum(r * r, axis=1) + self.lam * np.sum(flat * flat, axis=1)
        steps = int(np.sum(N - start))
        self.reported.append(steps)
        return cost, steps

    def hessian_U(self):
        """Hessian of J in vec(U) (row-major, index k * n_u + i)."""
        return 2.0 * (self.G.T @ self.G + self.lam * np.eye(N * N_U))

    def grad_U(self, U):
        u = U.ravel()
        return (2.0 * self.G.T @ (self.G @ u - self.t) + 2.0 * self.lam * u).reshape(U.shape)

    def lsq_system(self, Phi):
        """``J(z) = ||A vec(z) - b||^2`` with ``U = Phi z``."""
        P = np.kron(Phi, np.eye(N_U))  # vec(U) = P vec(z)
        A = np.vstack([self.G @ P, np.sqrt(self.lam) * P])
        b = np.concatenate([self.t, np.zeros(N * N_U)])
        return A, b, P


# --- KnotBasis ----------------------------------------------------------------------------


@given(N_=st.integers(1, 60), spacing=st.integers(1, 15))
@settings(max_examples=80, deadline=None)
def test_knot_basis_is_a_partition_of_unity_of_hat_functions(N_, spacing):
    basis = KnotBasis(N_, spacing)
    knots, Phi, first = basis.knots, basis.matrix, basis.first_touch
    assert knots[0] == 0 and knots[-1] == N_ - 1 and np.all(np.diff(knots) > 0)
    assert np.all(np.diff(knots) <= spacing)
    assert Phi.shape == (N_, knots.size)
    np.testing.assert_allclose(Phi.sum(axis=1), 1.0, rtol=0, atol=1e-14)
    np.testing.assert_array_equal(Phi[knots], np.eye(knots.size))
    assert np.all(Phi >= 0)
    t = np.arange(N_)
    for j, kj in enumerate(knots):
        lo = knots[j - 1] if j > 0 else kj
        hi = knots[j + 1] if j + 1 < knots.size else kj
        # hat: zero outside (lo, hi), linear on each side, 1 at its knot
        assert np.all(Phi[(t <= lo) & (t != kj), j] == 0) and np.all(Phi[(t >= hi) & (t != kj), j] == 0)
        left = (t > lo) & (t <= kj)
        np.testing.assert_allclose(Phi[left, j], (t[left] - lo) / max(kj - lo, 1), atol=1e-14)
        right = (t >= kj) & (t < hi)
        np.testing.assert_allclose(Phi[right, j], (hi - t[right]) / max(hi - kj, 1), atol=1e-14)
        # first_touch: the first step the knot's hat function is non-zero
        assert np.all(Phi[: first[j], j] == 0) and Phi[first[j], j] > 0


def test_knot_basis_spacing_one_is_identity_and_knot_values_reproduce():
    np.testing.assert_array_equal(KnotBasis(N, 1).matrix, np.eye(N))
    rng = np.random.default_rng(0)
    U = rng.standard_normal((N, N_U))
    np.testing.assert_array_equal(KnotBasis(N, 1).matrix @ U, U)
    basis = KnotBasis(23, 5)  # knots 0, 5, 10, 15, 20, 22
    assert basis.knots.tolist() == [0, 5, 10, 15, 20, 22]
    assert basis.first_touch.tolist() == [0, 1, 6, 11, 16, 21]
    U = rng.standard_normal((23, 3))
    z = U[basis.knots]
    np.testing.assert_array_equal((basis.matrix @ z)[basis.knots], U[basis.knots])
    # a control linear between the knots is reproduced everywhere
    knots = basis.knots
    lin = np.stack([np.interp(np.arange(23), knots, rng.standard_normal(knots.size)) for _ in range(3)], axis=1)
    np.testing.assert_allclose(basis.matrix @ lin[basis.knots], lin, rtol=0, atol=1e-13)


def test_perturbing_a_knot_leaves_controls_before_first_touch_unchanged():
    basis = KnotBasis(N, 4)
    obj = Objective(Quadratic(), basis, N_U, h=1e-3)
    z = np.random.default_rng(1).standard_normal((basis.knots.size, N_U))
    U0 = obj.controls(z)
    for j, s in enumerate(basis.first_touch):
        dz = np.zeros_like(z)
        dz[j, 1] = 1.0
        dU = obj.controls(z + dz) - U0
        assert np.all(dU[:s] == 0) and np.any(dU[s] != 0)


# --- the finite-difference gradient -------------------------------------------------------


@pytest.mark.parametrize("spacing", [1, 3])
def test_forward_difference_gradient_has_the_exact_quadratic_error(spacing):
    """For a quadratic, (J(z + h e) - J(z)) / h = g.e + (h/2) e'He exactly (up to round-off)."""
    q = Quadratic(seed=2)
    basis = KnotBasis(N, spacing)
    Phi = basis.matrix
    z = np.random.default_rng(3).standard_normal((basis.knots.size, N_U))
    A, b, P = q.lsq_system(Phi)
    g_exact = Phi.T @ q.grad_U(Phi @ z)
    H_diag = np.einsum("ij,ik,kj->j", P, q.hessian_U(), P).reshape(z.shape)
    errors = []
    for h in (1e-2, 1e-3, 1e-4):
        obj = Objective(q, basis, N_U, h=h)
        J, g = obj.value_and_grad(z)
        assert J == pytest.approx(np.sum((A @ z.ravel() - b) ** 2), rel=1e-12)
        np.testing.assert_allclose(g - g_exact, 0.5 * h * H_diag, rtol=0, atol=1e-7)
        errors.append(np.abs(g - g_exact).max())
    # O(h): ten times smaller h, ten times smaller error
    np.testing.assert_allclose(np.array(errors[:-1]) / errors[1:], 10.0, rtol=0.05)


def test_backward_difference_at_the_upper_bound():
    q = Quadratic(seed=4)
    basis = KnotBasis(N, 1)
    h = 1e-3
    upper = np.array([0.5, 1.0])
    obj = Objective(q, basis, N_U, h=h, lower=np.array([-1.0, -1.0]), upper=upper)
    z = np.random.default_rng(5).uniform(-1.0, 0.0, (N, N_U))
    z[::3, 0] = upper[0]                 # at the bound
    z[1::4, 1] = upper[1] - 0.3 * h      # within h of it
    seen = []

    def evaluate(U, start):
        seen.append(U.copy())
        return q(U, start)

    obj.evaluate = evaluate
    _, g = obj.value_and_grad(z)
    assert np.all(seen[0] <= upper + 1e-15), "a perturbed rollout left the bounds"
    backward = z + h > upper
    assert backward.sum() == 4 + 3
    H_diag = np.diag(q.hessian_U()).reshape(z.shape)
    g_exact = q.grad_U(z)
    sign = np.where(backward, -1.0, 1.0)
    np.testing.assert_allclose(g - g_exact, sign * 0.5 * h * H_diag, rtol=0, atol=1e-7)


def test_objective_counts_evaluations_and_model_steps():
    q = Quadratic()
    basis = KnotBasis(N, 4)
    obj = Objective(q, basis, N_U, h=1e-4)
    z = np.zeros((basis.knots.size, N_U))
    obj.value_and_grad(z)
    # one reference (N steps) + one candidate per (knot, input) from its first touch
    expected = N + N_U * int(np.sum(N - basis.first_touch))
    assert q.reported == [expected]
    assert obj.model_steps == expected and obj.evaluations == 1


# --- optimizers ---------------------------------------------------------------------------


def _problem(spacing, seed=6):
    q = Quadratic(seed=seed)
    basis = KnotBasis(N, spacing)
    A, b, P = q.lsq_system(basis.matrix)
    return q, basis, A, b


def _exact_minimizer(A, b, lower=None, upper=None, shape=None):
    if lower is None:
        z = np.linalg.lstsq(A, b, rcond=None)[0]
    else:
        lo = np.broadcast_to(lower, shape).ravel()
        hi = np.broadcast_to(upper, shape).ravel()
        z = lsq_linear(A, b, bounds=(lo, hi), method="bvls", tol=1e-14).x
    return z.reshape(shape)


@pytest.mark.parametrize("spacing", [1, 3])
def test_gradient_descent_reaches_the_unconstrained_minimizer(spacing):
    q, basis, A, b = _problem(spacing)
    shape = (basis.knots.size, N_U)
    z_star = _exact_minimizer(A, b, shape=shape)
    L = 2 * np.linalg.eigvalsh(A.T @ A).max()  # Lipschitz constant of the gradient
    obj = Objective(q, basis, N_U, h=1e-7)
    res = gradient_descent(obj, np.zeros(shape), alpha=1.0 / L, tol=1e-6, max_iter=5000)
    assert res.converged
    np.testing.assert_allclose(res.z, z_star, rtol=0, atol=1e-5)
    costs = res.cost_history
    assert np.all(np.diff(costs) <= 1e-12 * costs[0])
    assert res.cost == costs[-1] and res.iterations == costs.size - 1
    # steps_history: the cumulative model steps reported by evaluate, one entry per cost
    np.testing.assert_array_equal(res.steps_history, np.cumsum(q.reported))
    assert np.all(np.diff(res.steps_history) > 0)


def test_gradient_descent_with_bounds_reaches_the_box_constrained_minimizer():
    q, basis, A, b = _problem(1)
    shape = (N, N_U)
    lower, upper = np.array([-0.3, 0.0]), np.array([0.4, 0.5])
    z_free = _exact_minimizer(A, b, shape=shape)
    assert np.any(z_free < lower) and np.any(z_free > upper)  # the bounds bite
    z_star = _exact_minimizer(A, b, lower, upper, shape)
    L = 2 * np.linalg.eigvalsh(A.T @ A).max()
    obj = Objective(q, basis, N_U, h=1e-7, lower=lower, upper=upper)
    res = gradient_descent(obj, np.full(shape, 0.1), alpha=1.0 / L, tol=0.0, max_iter=3000)
    assert np.all(res.z >= lower) and np.all(res.z <= upper)
    np.testing.assert_allclose(res.z, z_star, rtol=0, atol=1e-5)
    # KKT with the analytic gradient: zero inside, pushing outwards at an active bound
    g = q.grad_U(res.z)
    at_lo = np.isclose(res.z, lower, atol=1e-9)
    at_hi = np.isclose(res.z, upper, atol=1e-9)
    inside = ~(at_lo | at_hi)
    assert at_lo.any() and at_hi.any() and inside.any()
    assert np.all(g[at_lo] >= -1e-5) and np.all(g[at_hi] <= 1e-5)
    assert np.abs(g[inside]).max() < 1e-4
    assert np.all(np.diff(res.cost_history) <= 1e-12 * res.cost_history[0])


def test_gradient_descent_with_bounds_stops_at_the_constrained_minimizer():
    q, basis, A, b = _problem(1)
    shape = (N, N_U)
    lower, upper = np.array([-0.3, 0.0]), np.array([0.4, 0.5])
    z_star = _exact_minimizer(A, b, lower, upper, shape)
    obj = Objective(q, basis, N_U, h=1e-7, lower=lower, upper=upper)
    res = gradient_descent(obj, z_star, alpha=1e-3, tol=1e-3, max_iter=50)
    assert res.converged and res.iterations == 0


def test_gradient_descent_respects_max_iter_and_reports_history():
    q, basis, A, b = _problem(1)
    obj = Objective(q, basis, N_U, h=1e-6)
    res = gradient_descent(obj, np.zeros((N, N_U)), alpha=1e-3, tol=0.0, max_iter=5)
    assert res.iterations == 5 and not res.converged
    assert res.cost_history.shape == (6,) and res.steps_history.shape == (6,)
    assert len(q.reported) == 6
    assert res.steps_history.dtype.kind == "i"
    res0 = gradient_descent(Objective(q, basis, N_U, h=1e-6), np.zeros((N, N_U)), alpha=1e-3, tol=0.0, max_iter=0)
    assert res0.iterations == 0 and res0.cost_history.shape == (1,)
    np.testing.assert_array_equal(res0.z, 0.0)


def test_gradient_descent_is_the_papers_iteration():
    # One step from z0 is exactly z0 - alpha * (the FD gradient at z0), without bounds.
    q, basis, A, b = _problem(1)
    z0 = np.random.default_rng(7).standard_normal((N, N_U))
    _, g0 = Objective(q, basis, N_U, h=1e-5).value_and_grad(z0)
    res = gradient_descent(Objective(q, basis, N_U, h=1e-5), z0, alpha=0.05, tol=0.0, max_iter=1)
    np.testing.assert_array_equal(res.z, z0 - 0.05 * g0)


@pytest.mark.parametrize("bounded", [False, True])
@pytest.mark.parametrize("spacing", [1, 3])
def test_lbfgsb_reaches_the_minimizer_in_few_iterations(bounded, spacing):
    q, basis, A, b = _problem(spacing)
    shape = (basis.knots.size, N_U)
    lower, upper = (np.array([-0.3, 0.0]), np.array([0.4, 0.5])) if bounded else (None, None)
    z_star = _exact_minimizer(A, b, lower, upper, shape)
    obj = Objective(q, basis, N_U, h=1e-8, lower=lower, upper=upper)
    res = lbfgsb(obj, np.full(shape, 0.1), tol=1e-9, max_iter=60)
    np.testing.assert_allclose(res.z, z_star, rtol=0, atol=1e-5)
    assert res.iterations <= 40
    if bounded:
        assert np.all(res.z >= lower) and np.all(res.z <= upper)
    assert res.cost_history.size == res.iterations + 1
    assert np.all(np.diff(res.cost_history) <= 1e-12 * res.cost_history[0])
    assert np.all(np.diff(res.steps_history) >= 0) and res.steps_history[-1] <= obj.model_steps
    J_star = np.sum((A @ z_star.ravel() - b) ** 2)
    assert res.cost == pytest.approx(J_star, rel=1e-9)
