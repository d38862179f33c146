"""The noise-free-Jacobian Gauss-Newton (the default optimizer) against independent truth.

On a linear model with centred ensemble noise the EnKF belief mean *is* the noise-free rollout
and the belief's spread does not depend on the controls, so the approximation is exact there:
its normal equations must equal those of the exact residual Jacobian, and it must reach the
linear least-squares optimum (scipy lstsq / BVLS on the explicit problem).
"""

import numpy as np
import pytest
from scipy.optimize import lsq_linear

from soc_cli.models import CheckedModel
from soc_cli.numerics.planning import enkf
from soc_cli.numerics.planning.belief import BeliefProblem
from soc_cli.numerics.cost import TaskCost
from soc_cli.numerics.planning.optimize import (KnotBasis, NominalObjective, OptimizeResult, ResidualObjective,
                                       nominal_gauss_newton)
from tests.plugins.linear import LinearChain

N, SPACING = 14, 3


def linear_problem(lower=None, upper=None, m=6, initial_std=0.5, seed=0, transient_weight=0.1, remember=False):
    chain = LinearChain(n=6, n_u=2, n_y=2)
    model = CheckedModel(chain, "chain")
    cost = TaskCost.build(target=np.full(6, 3.0), N=N, dt=chain.dt, hold_start=0.5, transient_weight=transient_weight,
                          hold_weight=1.0, control_weight=0.01, covariance_weight=0.2, band=None,
                          u_lower=lower, u_upper=upper)
    noise = enkf.draw_noise(np.random.default_rng(seed), m, N, np.full(6, initial_std),
                            0.3 * np.eye(2), 0.2 * np.eye(2))
    return chain, BeliefProblem(model, cost, noise, chain.initial_state(), 10**6, remember=remember)


def explicit_least_squares(chain, belief, basis):
    """The state and control residuals as an explicit affine map of z: r = G z - t (independent
    of the tool: built from the chain's own matrices)."""
    Phi = basis.matrix
    n_x, n_u = chain.n_x, chain.n_u
    cost = belief.cost
    P = Phi.shape[1] * n_u
    rows_G, rows_t = [], []
    x_free = chain.x0.copy()
    resp = np.zeros((n_x, P))          # d x_k / d z
    E = np.kron(Phi, np.eye(n_u)).reshape(N, n_u, P)   # d u_k / d z
    for k in range(N):
        x_free = chain.A @ x_free
        resp = chain.A @ resp + chain.B @ E[k]
        w = np.sqrt(cost.weights[k + 1] / n_x)
        rows_G.append(w * resp)
        rows_t.append(w * (cost.target - x_free))
    rows_G.append(np.sqrt(cost.control_weight) * np.kron(Phi, np.eye(n_u)))
    rows_t.append(np.zeros(N * n_u))
    return np.vstack(rows_G), np.concatenate(rows_t)


def test_normal_equations_equal_the_exact_jacobians_on_a_linear_model():
    chain, belief = linear_problem()
    basis = KnotBasis(N, SPACING)
    z = np.random.default_rng(1).uniform(-1, 1, (basis.knots.size, 2))
    nominal = NominalObjective(belief, basis, h=1e-3)
    r = nominal.residual(z)
    JtJ, Jtr = nominal.normal_equations(z, r)
    exact = ResidualObjective.from_belief(belief, basis, 1e-3)
    r_exact, J_exact = exact.residual_and_jacobian(z)
    np.testing.assert_allclose(r, r_exact, rtol=0, atol=1e-12)
    scale = np.abs(J_exact.T @ J_exact).max()
    np.testing.assert_allclose(JtJ, J_exact.T @ J_exact, rtol=0, atol=1e-8 * scale)
    np.testing.assert_allclose(Jtr, J_exact.T @ r_exact, rtol=0, atol=1e-8 * np.abs(J_exact.T @ r_exact).max())
    # and both match the chain's own matrices
    G, _ = explicit_least_squares(chain, belief, basis)
    n_state = N * chain.n_x
    J_no_cov = np.delete(J_exact, np.s_[n_state:n_state + N], axis=0)
    np.testing.assert_allclose(J_no_cov, G, rtol=0, atol=1e-7)
    assert np.abs(J_exact[n_state:n_state + N]).max() < 1e-8   # the spread ignores the controls


@pytest.mark.parametrize("bounded", [False, True])
def test_it_reaches_the_least_squares_optimum(bounded):
    lower, upper = (np.full(2, -0.5), np.full(2, 0.8)) if bounded else (None, None)
    chain, belief = linear_problem(lower, upper)
    basis = KnotBasis(N, SPACING)
    G, t = explicit_least_squares(chain, belief, basis)
    P = G.shape[1]
    if bounded:
        best = lsq_linear(G, t, bounds=(np.full(P, -0.5), np.full(P, 0.8)), method="bvls", tol=1e-14).x
        assert np.any(np.isclose(best, 0.8)) or np.any(np.isclose(best, -0.5))   # a bound is active
    else:
        best = np.linalg.lstsq(G, t, rcond=None)[0]
    obj = NominalObjective(belief, basis, h=1e-3)
    out = nominal_gauss_newton(obj, np.zeros((basis.knots.size, 2)), tol=0.0, max_iter=20, ftol=1e-12)
    np.testing.assert_allclose(out.z.ravel(), best, rtol=0, atol=1e-5)
    # the cost it reports is the exact EnKF cost at its point
    r = obj.residual(out.z)
    assert out.cost == pytest.approx(float(r @ r), rel=1e-12)
    assert out.cost_history[0] > out.cost_history[-1] and np.all(np.diff(out.cost_history) <= 0)
    assert np.all(np.diff(out.steps_history) > 0)
    assert out.iterations <= 6 and "exact" not in out.message


class _Quadratic:
    """J(z) = ||A z - b||^2 with a deliberately wrong model (J'r of the wrong sign)."""

    def __init__(self, P=4, wrong=True):
        rng = np.random.default_rng(2)
        self.A, self.b = rng.standard_normal((8, P)), rng.standard_normal(8)
        self.lower = self.upper = None
        self.model_steps = 0
        self.wrong = wrong
        self.exact_calls = 0

    def residual(self, z):
        self.model_steps += 1
        return self.A @ z.ravel() - self.b

    def normal_equations(self, z, r):
        g = self.A.T @ r
        return self.A.T @ self.A, -g if self.wrong else g

    def exact_gradient(self, z):
        self.exact_calls += 1
        return 2 * self.A.T @ (self.A @ z.ravel() - self.b)


def test_a_poor_model_switches_to_the_exact_gradient_and_says_so():
    obj = _Quadratic(wrong=True)
    out = nominal_gauss_newton(obj, np.zeros((4, 1)), tol=1e-9, max_iter=30, ftol=1e-14)
    assert isinstance(out, OptimizeResult)
    assert "exact EnKF gradient" in out.message and obj.exact_calls >= 1
    best = np.linalg.lstsq(obj.A, obj.b, rcond=None)[0]
    np.testing.assert_allclose(out.z.ravel(), best, atol=1e-6)
    good = _Quadratic(wrong=False)
    out = nominal_gauss_newton(good, np.zeros((4, 1)), tol=1e-9, max_iter=30, ftol=1e-14)
    assert good.exact_calls == 0 and "exact" not in out.message


def test_a_stationary_point_on_the_bounds_stops_without_the_exact_gradient():
    """Started where the bounded optimum is (every parameter at a bound it pushes against), the
    step is zero: it stops at once instead of refusing trials until the fallback."""
    obj = _Quadratic(wrong=False)
    obj.A, obj.b = np.diag([1.0, 2.0, 3.0, 4.0]), np.array([5.0, -5.0, 5.0, -5.0])   # optimum far outside
    obj.lower, obj.upper = np.full((4, 1), -1.0), np.full((4, 1), 1.0)
    z0 = np.array([[1.0], [-1.0], [1.0], [-1.0]])       # the bounded optimum, a corner of the box
    out = nominal_gauss_newton(obj, z0, tol=0.0, max_iter=10, ftol=1e-14)
    assert out.converged and obj.exact_calls == 0
    assert "projected gradient" in out.message or "vanished" in out.message
    np.testing.assert_array_equal(out.z, z0)
    assert out.iterations == 0


def overlapped_jobs(monkeypatch) -> list:
    """The normal equations' products on a second thread from now on, whatever their size: the
    list every job handed to it is appended to."""
    from soc_cli.numerics.planning import belief as belief_module

    monkeypatch.setattr(belief_module, "OVERLAP_SIZE", 0)
    monkeypatch.setattr(belief_module, "_cpus", lambda: 2)
    jobs = []

    class Counted(belief_module.ThreadPoolExecutor):
        def submit(self, fn, *args):
            jobs.append(fn)
            return super().submit(fn, *args)

    monkeypatch.setattr(belief_module, "ThreadPoolExecutor", Counted)
    return jobs


def test_normal_equations_overlapped_with_the_model_are_the_inline_bits(monkeypatch):
    """Step k's products on a second thread while the model takes step k + 1 (belief._Overlap)
    add in step order: J'J and J'r are bit for bit the inline ones (the truth: the same code
    with the thread off), and they still equal the explicit least-squares problem's."""
    from soc_cli.numerics.planning import belief as belief_module

    chain, belief = linear_problem()
    basis = KnotBasis(N, SPACING)
    z = np.random.default_rng(3).uniform(-1, 1, (basis.knots.size, 2))
    obj = NominalObjective(belief, basis, 1e-3)
    r = obj.residual(z)
    monkeypatch.setattr(belief_module, "OVERLAP_SIZE", 10**18)
    inline = obj.normal_equations(z, r)
    threads = overlapped_jobs(monkeypatch)
    overlapped = obj.normal_equations(z, r)
    assert len(threads) == N          # every step's products went to the second thread
    assert np.array_equal(inline[0], overlapped[0]) and np.array_equal(inline[1], overlapped[1])
    G, _ = explicit_least_squares(chain, belief, basis)
    np.testing.assert_allclose(overlapped[0], G.T @ G, rtol=1e-6, atol=1e-9)


def test_normal_equations_in_row_blocks_are_the_one_batch_bits():
    """The active rows stepped in blocks of max_rollouts rows (joins filling the last block) give
    the bits of one batch (the truth: the same problem in one block; heat1d's step is row by row,
    so a row's bits do not depend on its batch)."""
    from soc_cli import build_model

    model = build_model({"name": "heat1d", "params": {"n": 30}})
    n_x, n_u = model.n_x, model.n_u
    x0 = model.initial_state()
    cost = TaskCost.build(target=np.full(n_x, 150.0), N=N, dt=model.dt, hold_start=0.5 * N * model.dt,
                          transient_weight=0.1, hold_weight=1.0, control_weight=0.01, covariance_weight=0.2,
                          band=None, u_lower=None, u_upper=None)
    noise = enkf.draw_noise(np.random.default_rng(0), 6, N, np.full(n_x, 0.5), 0.3 * np.eye(n_u),
                            0.2 * np.eye(model.n_y))
    basis = KnotBasis(N, SPACING)
    z = np.random.default_rng(4).uniform(0, 5, (basis.knots.size, n_u))
    one = NominalObjective(BeliefProblem(model, cost, noise, x0, 10**6), basis, 1e-3)
    r = one.residual(z)
    want = one.normal_equations(z, r)
    for rows in (1, 2, 3, 7):
        got = NominalObjective(BeliefProblem(model, cost, noise, x0, rows), basis, 1e-3).normal_equations(z, r)
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1]), rows


def test_times_of_weight_zero_add_nothing_and_are_skipped(monkeypatch):
    """With no transient weight the state residuals before the hold are zero: their products
    are not formed (one job per weighted time), J'J and J'r still equal the explicit least-squares
    problem's, and adding a product of zeros (+0 or -0, what such a time gave) leaves a sum's
    bits as they are, so skipping it is the same bits."""
    chain, belief = linear_problem(transient_weight=0.0)
    cost = belief.cost
    weighted = int(np.count_nonzero(cost.weights[1:]))
    assert 0 < weighted < N
    basis = KnotBasis(N, SPACING)
    z = np.random.default_rng(5).uniform(-1, 1, (basis.knots.size, 2))
    obj = NominalObjective(belief, basis, 1e-3)
    r = obj.residual(z)
    jobs = overlapped_jobs(monkeypatch)
    JtJ, Jtr = obj.normal_equations(z, r)
    assert len(jobs) == weighted
    G, t = explicit_least_squares(chain, belief, basis)
    np.testing.assert_allclose(JtJ, G.T @ G, rtol=1e-6, atol=1e-9)
    # the invariant behind the skip: S + Z Z' and S + Z r are S itself for zeros of either sign
    rng = np.random.default_rng(6)
    Z = np.where(rng.random((5, 40)) < 0.5, -0.0, 0.0)
    S = rng.standard_normal((5, 5))
    S[0, 0] = 0.0
    assert (S + Z @ Z.T).tobytes() == S.tobytes()
    assert (S[0] + Z @ rng.standard_normal(40)).tobytes() == S[0].tobytes()
