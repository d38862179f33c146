"""Gauss-Newton on residuals: exact on linear least squares, bounds by BVLS, and ||r||^2 == J."""

import numpy as np
import pytest
from scipy.optimize import lsq_linear

from soc_cli import build_model, load_config
from soc_cli.numerics.planning.optimize import KnotBasis, ResidualObjective, gauss_newton
from soc_cli.numerics.planning.belief import make_evaluator
from soc_cli.stages.optimize import ensemble_noise
from soc_cli.stages.problem import build_problem

N, N_U = 12, 2


class LinearResiduals:
    """``r(U) = [G vec(U) - t; sqrt(lam) vec(U)]`` as a batched black-box evaluator."""

    def __init__(self, seed=0, lam=0.1, n_rows=10):
        rng = np.random.default_rng(seed)
        self.G = rng.standard_normal((n_rows, N * N_U)) / np.sqrt(N)
        self.t = rng.standard_normal(n_rows) * 3.0
        self.lam = lam

    def __call__(self, U, start):
        for c, s in enumerate(start):
            assert np.array_equal(U[c, :s], U[0, :s])
        flat = U.reshape(U.shape[0], -1)
        return np.hstack([flat @ self.G.T - self.t, np.sqrt(self.lam) * flat]), int(np.sum(N - start))

    def system(self, Phi):
        P = np.kron(Phi, np.eye(N_U))
        return np.vstack([self.G @ P, np.sqrt(self.lam) * P]), np.concatenate([self.t, np.zeros(N * N_U)])


@pytest.mark.parametrize("spacing", [1, 3])
def test_jacobian_of_linear_residuals_is_exact(spacing):
    res = LinearResiduals()
    basis = KnotBasis(N, spacing)
    obj = ResidualObjective(res, basis, N_U, h=1e-3)
    z = np.random.default_rng(1).standard_normal((basis.knots.size, N_U))
    r, J = obj.residual_and_jacobian(z)
    A, b = res.system(basis.matrix)
    np.testing.assert_allclose(J, A, atol=1e-9)          # linear: forward differences are exact
    np.testing.assert_allclose(r, A @ z.ravel() - b, atol=1e-12)


def test_unbounded_minimizer_in_one_step():
    res = LinearResiduals()
    basis = KnotBasis(N, 3)
    obj = ResidualObjective(res, basis, N_U, h=1e-4)
    out = gauss_newton(obj, np.zeros((basis.knots.size, N_U)), tol=1e-12, max_iter=10)
    A, b = res.system(basis.matrix)
    z_star = np.linalg.lstsq(A, b, rcond=None)[0]
    np.testing.assert_allclose(out.z.ravel(), z_star, atol=1e-7)
    assert out.cost == pytest.approx(np.sum((A @ z_star - b) ** 2), rel=1e-10)
    assert out.iterations <= 8  # the trust region grows from its initial radius
    assert np.all(np.diff(out.cost_history) <= 1e-12 * out.cost_history[0])
    assert np.all(np.diff(out.steps_history) > 0)


def test_bounded_minimizer_equals_bvls():
    res = LinearResiduals(seed=4)
    basis = KnotBasis(N, 2)
    lower, upper = np.array([-0.2, 0.0]), np.array([0.3, 0.6])
    obj = ResidualObjective(res, basis, N_U, h=1e-5, lower=lower, upper=upper)
    out = gauss_newton(obj, np.zeros((basis.knots.size, N_U)), tol=1e-12, max_iter=30)
    A, b = res.system(basis.matrix)
    k = basis.knots.size
    ref = lsq_linear(A, b, bounds=(np.tile(lower, k), np.tile(upper, k)), method="bvls", tol=1e-14)
    assert ref.active_mask.any(), "the bounds should be active in this test"
    np.testing.assert_allclose(out.z.ravel(), ref.x, atol=1e-6)
    assert np.all(out.z >= lower - 1e-12) and np.all(out.z <= upper + 1e-12)


def test_max_iter_counts_jacobians():
    res = LinearResiduals()
    obj = ResidualObjective(res, KnotBasis(N, 1), N_U, h=1e-4)
    out = gauss_newton(obj, np.zeros((N, N_U)), tol=0.0, max_iter=0)
    assert out.iterations == 0 and obj.jacobians == 1 and out.cost_history.shape == (1,)


def test_squared_residuals_are_the_belief_cost():
    """The residual form and the scalar EnKF cost are the same function of the controls."""
    cfg = load_config("configs/heat1d_smoke.yaml")
    model = build_model(cfg.model)
    problem = build_problem(cfg, model)
    cost, noise, x0 = problem.cost, ensemble_noise(cfg, problem), model.initial_state()
    U = np.random.default_rng(0).uniform(0, 10, (3, cfg.horizon.steps, model.n_u))
    start = np.zeros(3, dtype=int)
    J, _ = make_evaluator(model, cost, noise, x0, 10**6)(U, start)
    R, _ = make_evaluator(model, cost, noise, x0, 10**6, residuals=True)(U, start)
    np.testing.assert_allclose(np.sum(R * R, axis=1), J, rtol=1e-12)


def test_auto_takes_the_nominal_method_and_an_explicit_gauss_newton_is_refused_when_too_big(monkeypatch):
    import soc_cli.stages.optimize as stage
    from soc_cli.errors import ConfigError

    cfg = load_config("configs/heat1d_smoke.yaml")
    problem = build_problem(cfg, build_model(cfg.model))
    auto = cfg.with_overrides({"optimize.method": "auto"})
    assert stage.plan(auto, problem).method == "gauss_newton_nominal"
    explicit = cfg.with_overrides({"optimize.method": "gauss_newton"})
    assert stage.plan(explicit, problem).method == "gauss_newton"
    # a budget where the residual Jacobian does not fit; the nominal method's P^2 does
    monkeypatch.setattr(stage, "MEMORY_BUDGET", 1000 * 43 * 8)
    assert stage.plan(auto, problem).method == "gauss_newton_nominal"
    with pytest.raises(ConfigError, match="optimize.method"):
        stage.plan(explicit, problem)   # gauss_newton asked for explicitly
    monkeypatch.setattr(stage, "MEMORY_BUDGET", 10_000)   # only L-BFGS-B's few vectors fit
    assert stage.plan(auto, problem).method == "lbfgsb"
