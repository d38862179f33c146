"""Open-loop trajectory optimization in belief space (paper Sec. III.B, Algorithm 1).

The controls are ``U = Phi z``: ``z`` holds the values at knots every ``s`` steps, linear in
between (``s = 1``: every control variable is free, as in the paper). Gradients are forward
differences, every parameter perturbed by ``h``, all perturbed rollouts in one batched call
(:func:`soc_cli.numerics.planning.enkf.propagate`), each joining the batch at the first time its
perturbation touches, so the unperturbed prefix is not recomputed.

Methods
-------
gd
    The paper's Algorithm 1: ``U <- U - alpha grad``, stop when ``||grad|| < epsilon`` or after
    ``max_iter`` iterations. With bounds, the step is projected onto them (heaters can't cool);
    without bounds it is the paper's iteration exactly.
lbfgsb
    L-BFGS-B (scipy) on the knot values with the control bounds; same finite-difference gradient.
gauss_newton
    Bounded Gauss-Newton on the residuals whose squared norm is the cost.

Every method is one entry of :data:`OPTIMIZERS` (its run function, the objective it needs, its
default knot spacing, its memory); the config's ``optimize.method``, the preflight and the
optimize stage all read that table. ``auto`` is :func:`select_method`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy.optimize import minimize

__all__ = ["KnotBasis", "Objective", "ResidualObjective", "OptimizeResult", "gradient_descent", "lbfgsb",
           "gauss_newton", "Settings", "OptimizerSpec", "OPTIMIZERS", "MEMORY_BUDGET",
           "select_method", "n_parameters", "NominalObjective", "nominal_gauss_newton"]


@dataclass(frozen=True)
class KnotBasis:
    """Piecewise-linear control parameterization on ``N`` steps.

    Knots at ``t = 0, s, 2s, ...`` and always at ``N - 1``; ``U[k] = sum_j phi_j(k) z_j``.
    """

    N: int
    spacing: int

    @property
    def knots(self) -> np.ndarray:
        knots = np.arange(0, self.N, self.spacing)
        if knots[-1] != self.N - 1:
            knots = np.append(knots, self.N - 1)
        return knots

    @property
    def matrix(self) -> np.ndarray:
        """``Phi``, ``(N, n_knots)``: hat functions (identity for spacing 1)."""
        knots = self.knots
        t = np.arange(self.N)
        Phi = np.zeros((self.N, knots.size))
        for j in range(knots.size):
            e = np.zeros(knots.size)
            e[j] = 1.0
            Phi[:, j] = np.interp(t, knots, e)
        return Phi

    @property
    def first_touch(self) -> np.ndarray:
        """For each knot, the first time step its hat function is non-zero."""
        knots = self.knots
        return np.concatenate([[0], knots[:-1] + 1])


def perturbations(z: np.ndarray, h: float, upper: np.ndarray | None, basis: KnotBasis,
                  Phi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The candidates of one forward-difference gradient or Jacobian.

    Candidate 0 is ``z`` itself; candidate ``1 + (j n_u + i)`` perturbs knot ``j``, input ``i``
    by ``h`` (by ``-h`` where ``+h`` would cross the upper bound). Ordered by knot, so their
    start times (the first step each perturbation touches) are non-decreasing.

    Returns
    -------
    U : (P+1, N, n_u) controls; start : (P+1,) int; step : (P,) signed perturbation sizes
    """
    n_u = z.shape[1]
    P = z.size
    step = np.full(z.shape, h)
    if upper is not None:
        step = np.where(z + h > upper, -h, step)
    Z = np.repeat(z[None], P + 1, axis=0)
    jj, ii = np.divmod(np.arange(P), n_u)
    Z[1 + np.arange(P), jj, ii] += step[jj, ii]
    start = np.concatenate([[0], basis.first_touch[jj]])
    return Phi @ Z, start, step[jj, ii]


@dataclass
class _Perturbed:
    """What a finite-difference problem holds: the batched evaluator, the basis, the bounds."""

    evaluate: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, int]]
    basis: KnotBasis
    n_u: int
    h: float
    lower: np.ndarray | None = None
    upper: np.ndarray | None = None
    model_steps: int = 0
    _Phi: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._Phi = self.basis.matrix

    def controls(self, z: np.ndarray) -> np.ndarray:
        """``(n_knots, n_u) -> (N, n_u)``."""
        return self._Phi @ z

    @classmethod
    def from_belief(cls, belief, basis: KnotBasis, h: float):
        """The objective of an EnKF belief problem (:class:`soc_cli.numerics.planning.belief.BeliefProblem`)."""
        cost = belief.cost
        return cls(belief.evaluator(residuals=cls._residuals), basis, belief.model.n_u, h, cost.u_lower, cost.u_upper)

    _residuals = False


@dataclass
class Objective(_Perturbed):
    """The nominal cost as a function of knot values, with its finite-difference gradient.

    Parameters
    ----------
    evaluate : callable ``(U (C, N, n_u), start (C,)) -> (cost (C,), model_steps)``
        Batched belief-space cost (candidate 0 is the reference, see ``enkf.propagate``).
    basis : KnotBasis
    n_u : int
    h : float
        Finite-difference step.
    lower, upper : (n_u,) arrays or None
        Bounds; at an upper bound the difference is taken backwards so no rollout leaves them.
    """

    evaluations: int = 0

    def value_and_grad(self, z: np.ndarray) -> tuple[float, np.ndarray]:
        """Cost at ``z (n_knots, n_u)`` and its forward-difference gradient (same shape)."""
        U, start, step = perturbations(z, self.h, self.upper, self.basis, self._Phi)
        cost, steps = self.evaluate(U, start)
        self.model_steps += steps
        self.evaluations += 1
        return float(cost[0]), ((cost[1:] - cost[0]) / step).reshape(z.shape)


@dataclass
class OptimizeResult:
    """Outcome of an optimizer run.

    Attributes
    ----------
    z : (n_knots, n_u) array
        Final knot values; ``U = Phi z``.
    cost : float
    iterations : int
    converged : bool
    message : str
    cost_history, steps_history : (iterations+1,) arrays
        Cost after each iteration (entry 0: the initial guess) and the cumulative black-box
        state-steps when it was reached.
    """

    z: np.ndarray
    cost: float
    iterations: int
    converged: bool
    message: str
    cost_history: np.ndarray
    steps_history: np.ndarray


Progress = Callable[[int, float, float], None]


def gradient_descent(obj: Objective, z0: np.ndarray, alpha: float, tol: float, max_iter: int,
                     progress: Progress | None = None) -> OptimizeResult:
    """The paper's Algorithm 1 (projected onto the bounds when there are any).

    Each iteration costs one gradient (``n_knots * n_u + 1`` rollouts, one batch). The stopping
    test uses the projected gradient (the plain gradient without bounds, as in the paper).
    """
    lo = -np.inf if obj.lower is None else obj.lower
    hi = np.inf if obj.upper is None else obj.upper
    z = np.clip(z0, lo, hi)
    J, g = obj.value_and_grad(z)
    costs, steps = [J], [obj.model_steps]
    converged, it = False, 0
    while True:
        # Projected gradient: at an active bound the outward component cannot be followed.
        at_lo = np.isfinite(lo) & (z <= lo + 1e-12 * np.maximum(1.0, np.abs(np.nan_to_num(lo))))
        at_hi = np.isfinite(hi) & (z >= hi - 1e-12 * np.maximum(1.0, np.abs(np.nan_to_num(hi))))
        g_free = np.where((at_lo & (g > 0)) | (at_hi & (g < 0)), 0.0, g)
        gnorm = float(np.linalg.norm(g_free))
        if progress is not None:
            progress(it, J, gnorm)
        if gnorm < tol:
            converged = True
            break
        if it >= max_iter:
            break
        z = np.clip(z - alpha * g, lo, hi)
        J, g = obj.value_and_grad(z)
        it += 1
        costs.append(J)
        steps.append(obj.model_steps)
        if not np.isfinite(J):
            break
    message = "gradient norm below tol" if converged else f"stopped at max_iter = {max_iter}"
    return OptimizeResult(z, J, it, converged, message, np.array(costs), np.array(steps, dtype=np.int64))


def lbfgsb(obj: Objective, z0: np.ndarray, tol: float, max_iter: int,
           progress: Progress | None = None) -> OptimizeResult:
    """L-BFGS-B on the knot values with the control bounds.

    ``max_iter`` counts L-BFGS-B iterations; a line search may take more than one gradient in
    an iteration, and every one is counted in ``model_steps``.
    """
    shape = z0.shape
    lo = np.full(shape, -np.inf) if obj.lower is None else np.broadcast_to(obj.lower, shape)
    hi = np.full(shape, np.inf) if obj.upper is None else np.broadcast_to(obj.upper, shape)
    bounds = [(None if not np.isfinite(a) else float(a), None if not np.isfinite(b) else float(b))
              for a, b in zip(lo.ravel(), hi.ravel())]
    z_start = np.clip(z0, lo, hi)

    def fun(flat: np.ndarray) -> tuple[float, np.ndarray]:
        J, g = obj.value_and_grad(flat.reshape(shape))
        return J, g.ravel()

    J0, g0 = fun(z_start.ravel())
    costs, steps = [J0], [obj.model_steps]
    if progress is not None:
        progress(0, J0, float(np.linalg.norm(g0)))

    def callback(intermediate_result) -> None:
        costs.append(float(intermediate_result.fun))
        steps.append(obj.model_steps)
        if progress is not None:
            progress(len(costs) - 1, costs[-1], float("nan"))

    if max_iter == 0:
        return OptimizeResult(z_start, J0, 0, False, "max_iter = 0", np.array(costs), np.array(steps, dtype=np.int64))
    res = minimize(fun, z_start.ravel(), jac=True, method="L-BFGS-B", bounds=bounds, callback=callback,
                   options={"maxiter": max_iter, "gtol": tol, "ftol": 1e-12, "maxcor": 20})
    z = res.x.reshape(shape)
    iterations = len(costs) - 1
    converged = bool(res.success)
    message = str(res.message)
    return OptimizeResult(z, float(res.fun), iterations, converged, message,
                          np.array(costs), np.array(steps, dtype=np.int64))


@dataclass
class ResidualObjective(_Perturbed):
    """The nominal cost as a sum of squares ``J(z) = ||r(z)||^2``, with a finite-difference Jacobian.

    Parameters
    ----------
    evaluate : callable ``(U (C, N, n_u), start (C,)) -> (residuals (C, n_r), model_steps)``
        Batched residual vectors (candidate 0 is the reference).
    basis, n_u, h, lower, upper : as in :class:`Objective`.
    """

    jacobians: int = 0
    _residuals = True

    def residual(self, z: np.ndarray) -> np.ndarray:
        r, steps = self.evaluate(self.controls(z)[None], np.zeros(1, dtype=int))
        self.model_steps += steps
        return r[0]

    def residual_and_jacobian(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``r (n_r,)`` and ``dr/dz (n_r, n_knots * n_u)`` by forward differences (one batch)."""
        U, start, step = perturbations(z, self.h, self.upper, self.basis, self._Phi)
        R, steps = self.evaluate(U, start)
        self.model_steps += steps
        self.jacobians += 1
        return R[0], ((R[1:] - R[0]) / step[:, None]).T


class _IterationLimit(Exception):
    pass


def gauss_newton(obj: ResidualObjective, z0: np.ndarray, tol: float, max_iter: int,
                 progress: Progress | None = None) -> OptimizeResult:
    """Bounded Gauss-Newton (scipy's trust-region-reflective least squares) on ``||r(z)||^2``.

    The cost of the belief-space problem is a sum of squares, so the finite-difference Jacobian
    of the residuals — the same perturbed rollouts a gradient needs — gives a Gauss-Newton model
    of the cost; on nearly quadratic problems it converges in a handful of iterations where a
    gradient method needs a hundred. ``max_iter`` counts Jacobian evaluations (iterations).
    """
    from scipy.optimize import least_squares

    shape = z0.shape
    lo = np.full(shape, -np.inf) if obj.lower is None else np.broadcast_to(obj.lower, shape)
    hi = np.full(shape, np.inf) if obj.upper is None else np.broadcast_to(obj.upper, shape)
    z_start = np.clip(z0, lo, hi)
    costs: list[float] = []
    steps: list[int] = []
    best: dict[str, object] = {}
    cache: dict[bytes, np.ndarray] = {}

    def note(z: np.ndarray, r: np.ndarray) -> float:
        J = float(r @ r)
        if "J" not in best or J < best["J"]:
            best["J"], best["z"] = J, z.reshape(shape).copy()
        return J

    def fun(flat: np.ndarray) -> np.ndarray:
        key = flat.tobytes()
        if key in cache:
            return cache[key]
        r = obj.residual(flat.reshape(shape))
        note(flat, r)
        return r

    def jac(flat: np.ndarray) -> np.ndarray:
        if obj.jacobians >= max_iter + 1:
            raise _IterationLimit
        r, Jm = obj.residual_and_jacobian(flat.reshape(shape))
        cache.clear()
        cache[flat.tobytes()] = r
        costs.append(note(flat, r))
        steps.append(obj.model_steps)
        if progress is not None:
            progress(len(costs) - 1, costs[-1], float(np.linalg.norm(2 * Jm.T @ r)))
        return Jm

    # least_squares evaluates r at the start, then the Jacobian there: entry 0 of the history
    # is the initial guess.
    converged, message = False, f"stopped at max_iter = {max_iter}"
    try:
        res = least_squares(fun, z_start.ravel(), jac=jac, bounds=(lo.ravel(), hi.ravel()), method="dogbox",
                            x_scale="jac", ftol=1e-10, xtol=1e-10, gtol=max(tol, 1e-15),
                            max_nfev=50 * (max_iter + 1))
        converged = bool(res.status > 0)
        message = str(res.message)
    except _IterationLimit:
        pass
    return OptimizeResult(best["z"], float(best["J"]), len(costs) - 1, converged, message,
                          np.array(costs), np.array(steps, dtype=np.int64))


class NominalObjective:
    """``J(z) = ||r(z)||^2`` scored by the exact EnKF, with a Gauss-Newton model whose Jacobian
    comes from noise-free perturbed rollouts (one per parameter, not ``m + 1``).

    The state residuals' Jacobian is approximated on the noise-free rollout
    (:meth:`~soc_cli.numerics.planning.belief.BeliefProblem.nominal_normal_equations`), the covariance
    residuals get zero rows (the belief's spread hardly depends on the controls), the control
    residuals' rows are exact. Only ``J'J`` (P x P) and ``J'r`` are ever held.

    Parameters
    ----------
    belief : BeliefProblem
    basis : KnotBasis
    h : float, finite-difference step
    """

    def __init__(self, belief, basis: KnotBasis, h: float) -> None:
        self.belief, self.basis, self.h = belief, basis, h
        self.n_u = belief.model.n_u
        self.lower, self.upper = belief.cost.u_lower, belief.cost.u_upper
        self.model_steps = 0
        self.jacobians = 0
        self._Phi = basis.matrix
        N, n_x = basis.N, belief.x0.shape[0]
        self._n_state = N * n_x
        self._shape = (N, n_x)
        cost = belief.cost
        cw = cost.control_weight
        # the control residuals sqrt(cw) U = sqrt(cw) Phi z: their part of J'J is exact (with a
        # matrix R: kron(Phi' Phi, R); a rate weight R_d on the differences D Phi z likewise)
        R = cw * np.eye(self.n_u) if cost.control_matrix is None else cost.control_matrix
        self._JtJ_control = (cw * np.kron(self._Phi.T @ self._Phi, np.eye(self.n_u)) if cost.control_matrix is None
                             else np.kron(self._Phi.T @ self._Phi, R))
        self._R = R
        self._dPhi = None
        if cost.rate_weight is not None:
            self._dPhi = self._Phi[1:] - self._Phi[:-1]
            self._JtJ_control = self._JtJ_control + np.kron(self._dPhi.T @ self._dPhi, cost.rate_weight)
        # where the performance residuals start in r: after state, covariance and control
        self._n_perf_at = N * n_x + N + N * self.n_u

    @classmethod
    def from_belief(cls, belief, basis: KnotBasis, h: float) -> "NominalObjective":
        return cls(belief, basis, h)

    def controls(self, z: np.ndarray) -> np.ndarray:
        return self._Phi @ z

    def residual(self, z: np.ndarray) -> np.ndarray:
        """The exact EnKF residuals at ``z`` (their squared norm is the cost)."""
        r, steps = self.belief.residual(self.controls(z))
        self.model_steps += steps
        return r

    def normal_equations(self, z: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``J'J (P, P)`` and ``J'r (P,)`` of the Gauss-Newton model at ``z`` with residuals ``r``."""
        U, start, step = perturbations(z, self.h, self.upper, self.basis, self._Phi)
        cost = self.belief.cost
        r_perf = None
        if cost.performance is not None:
            n_z = cost.performance.n_z
            N = self._shape[0]
            r_perf = r[self._n_perf_at:self._n_perf_at + N * n_z].reshape(N, n_z)
        JtJ, Jtr, steps = self.belief.nominal_normal_equations(U, start, step,
                                                               r[: self._n_state].reshape(self._shape), r_perf)
        self.model_steps += steps
        self.jacobians += 1
        cw = cost.control_weight
        if cost.control_matrix is None and cost.control_reference is None and cost.rate_weight is None:
            return JtJ + self._JtJ_control, Jtr + cw * (self._Phi.T @ U[0]).ravel()
        D = U[0] if cost.control_reference is None else U[0] - cost.control_reference
        g = (self._Phi.T @ (D @ self._R)).ravel()
        if self._dPhi is not None:
            g = g + (self._dPhi.T @ ((U[0][1:] - U[0][:-1]) @ cost.rate_weight)).ravel()
        return JtJ + self._JtJ_control, Jtr + g

    def exact_gradient(self, z: np.ndarray) -> np.ndarray:
        """The forward-difference gradient of the exact EnKF cost (``(P + 1)(m + 1)`` rollouts)."""
        obj = Objective(self.belief.evaluator(), self.basis, self.n_u, self.h, self.lower, self.upper)
        _, g = obj.value_and_grad(z)
        self.model_steps += obj.model_steps
        return g.ravel()


def nominal_gauss_newton(obj: NominalObjective, z0: np.ndarray, tol: float, max_iter: int,
                         progress: Progress | None = None, ftol: float = 1e-5,
                         poor_after: int = 4) -> OptimizeResult:
    """Bounded Levenberg-Marquardt on the EnKF cost with the noise-free Gauss-Newton model.

    Each iteration takes one set of noise-free perturbed rollouts (``J'J``, ``J'r``), then
    solves the damped, bounded step ``min ||J dz + r||^2 + mu ||D dz||^2`` on the ``P x P``
    normal equations (``D^2 = diag(J'J)``, scipy ``lsq_linear`` on its Cholesky factor) and
    scores the trial point by the exact EnKF cost: a trial that does not lower it is refused
    and the damping raised (Nielsen's update).

    When the model is poor — strong noise or nonlinearity, so that ``poor_after`` trials in a row
    fail to lower the exact cost — the gradient of the model is replaced by the exact EnKF
    gradient (forward differences, ``(P + 1)(m + 1)`` rollouts per iteration) for the rest of
    the run, with ``J'J`` kept as the metric: slower, but every accepted step is a descent step
    of the true cost. The result's message says when that happened.

    Stops when an accepted step lowers the cost by less than ``ftol`` (relative), when the
    projected gradient is below ``tol``, or after ``max_iter`` iterations (Jacobians).
    """
    from scipy.linalg import solve_triangular
    from scipy.optimize import lsq_linear

    shape = z0.shape
    P = z0.size
    lo = np.full(P, -np.inf) if obj.lower is None else np.broadcast_to(obj.lower, shape).ravel()
    hi = np.full(P, np.inf) if obj.upper is None else np.broadcast_to(obj.upper, shape).ravel()
    z = np.clip(z0.ravel(), lo, hi)
    r = obj.residual(z.reshape(shape))
    J = float(r @ r)
    costs, steps = [J], [obj.model_steps]
    mu, nu = 1e-3, 2.0
    exact = False
    converged, message = False, f"stopped at max_iter = {max_iter}"
    it = 0
    while True:
        JtJ, g = obj.normal_equations(z.reshape(shape), r)
        if exact:
            g = 0.5 * obj.exact_gradient(z.reshape(shape))
        free = ~(((z <= lo) & (g > 0)) | ((z >= hi) & (g < 0)))
        gnorm = float(np.linalg.norm(2 * g[free]))
        if progress is not None:
            progress(it, J, gnorm)
        if gnorm <= tol:
            converged, message = True, "projected gradient below tol"
            break
        if it >= max_iter:
            break
        scale = np.maximum(np.diag(JtJ), 1e-12 * max(1.0, float(np.max(np.diag(JtJ)))))
        failures = 0
        outcome = None          # "accepted", "vanished" (no room to move) or "stalled"
        while outcome is None:
            # min 0.5 dz'M dz + g'dz = 0.5 ||L'dz + L^-1 g||^2 + const, M = L L'
            L = np.linalg.cholesky(JtJ + mu * np.diag(scale))
            b = -solve_triangular(L, g, lower=True)
            dz = lsq_linear(L.T, b, bounds=(lo - z, hi - z), method="bvls").x
            if np.linalg.norm(dz) <= 1e-12 * (1.0 + np.linalg.norm(z)):
                outcome = "vanished"        # a (bound-constrained) stationary point
                break
            pred = -(2 * g @ dz + dz @ JtJ @ dz)
            z_trial = np.clip(z + dz, lo, hi)
            r_trial = obj.residual(z_trial.reshape(shape))
            J_trial = float(r_trial @ r_trial)
            rho = (J - J_trial) / pred if pred > 0 else -1.0
            if np.isfinite(J_trial) and J_trial < J and rho > 1e-4:
                mu *= max(1 / 3, 1 - (2 * rho - 1) ** 3)
                nu = 2.0
                outcome = "accepted"
                break
            mu *= nu
            nu *= 2.0
            failures += 1
            if failures >= poor_after and not exact:
                exact = True
                message = (f"the noise-free Jacobian was poor at iteration {it + 1} ({failures} trials in a row "
                           "did not lower the EnKF cost): continued with the exact EnKF gradient")
                g = 0.5 * obj.exact_gradient(z.reshape(shape))
                mu, nu, failures = 1e-3, 2.0, 0
            elif failures >= 2 * poor_after + 10:
                message = "no step lowers the EnKF cost (stalled)"
                outcome = "stalled"
        if outcome == "vanished":
            converged = True
            message = (message + "; " if exact else "") + "the step vanished (stationary within the bounds)"
            break
        if outcome == "stalled":
            break
        decrease = (J - J_trial) / max(J, 1e-300)
        z, r, J = z_trial, r_trial, J_trial
        it += 1
        costs.append(J)
        steps.append(obj.model_steps)
        if decrease < ftol:
            converged = True
            message = (message + "; " if exact else "") + f"relative decrease below {ftol:g}"
            break
    if exact and not converged and "exact EnKF gradient" not in message:
        message += " (with the exact EnKF gradient)"
    return OptimizeResult(z.reshape(shape), J, it, converged, message, np.array(costs),
                          np.array(steps, dtype=np.int64))


# -- the registry ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Settings:
    """What a method may read of ``optimize.*``: iterations, tolerance, gd's step size."""

    max_iter: int
    tol: float
    step_size: float


@dataclass(frozen=True)
class OptimizerSpec:
    """One optimizer: how to run it and the facts the preflight needs.

    Attributes
    ----------
    run : ``(objective, z0 (n_knots, n_u), Settings, progress) -> OptimizeResult``
    objective : the class of what it optimizes, built by its ``from_belief(belief, basis, h)``:
        :class:`Objective` (cost and gradient), :class:`ResidualObjective` (residuals and their
        Jacobian) or :class:`NominalObjective` (exact residuals, noise-free normal equations).
    knot_spacing : its default control parameterization (``optimize.knot_spacing: null``)
    memory_bytes : ``(P, N, n_x, n_u) -> bytes`` the method holds beyond the rollouts, for
        ``P`` parameters; the preflight refuses a method above :data:`MEMORY_BUDGET`
    auto_rank : ``auto`` takes the lowest-ranked method whose memory fits (None: never)
    summary : one line for the docs and messages
    """

    run: Callable[..., OptimizeResult]
    objective: type
    knot_spacing: int
    memory_bytes: Callable[[int, int, int, int], int]
    auto_rank: int | None
    summary: str


def _jacobian_bytes(P: int, N: int, n_x: int, n_u: int) -> int:
    """The residual Jacobian, (P + 1) x N (n_x + 1 + n_u) floats, about four times over while it
    is assembled (the candidates' belief means, their residuals, the differences, the Jacobian):
    measured 15.7 GB at P = 100, N = 250, n_x = 10^4, where this gives 16 GB."""
    return 4 * (P + 1) * N * (n_x + 1 + n_u) * 8


OPTIMIZERS: dict[str, OptimizerSpec] = {
    "gauss_newton_nominal": OptimizerSpec(
        run=lambda obj, z0, s, progress: nominal_gauss_newton(obj, z0, s.tol, s.max_iter, progress),
        objective=NominalObjective, knot_spacing=10, memory_bytes=lambda P, N, n_x, n_u: 4 * P * P * 8 + P * n_x * 8,
        auto_rank=0,
        summary="bounded Levenberg-Marquardt on the EnKF cost, Jacobian from noise-free rollouts (the default)",
    ),
    "gauss_newton": OptimizerSpec(
        run=lambda obj, z0, s, progress: gauss_newton(obj, z0, s.tol, s.max_iter, progress),
        objective=ResidualObjective, knot_spacing=10, memory_bytes=_jacobian_bytes, auto_rank=None,
        summary="bounded Gauss-Newton (scipy least_squares, dogbox) on the EnKF cost's residuals",
    ),
    "lbfgsb": OptimizerSpec(
        run=lambda obj, z0, s, progress: lbfgsb(obj, z0, s.tol, s.max_iter, progress),
        objective=Objective, knot_spacing=10, memory_bytes=lambda P, N, n_x, n_u: 43 * P * 8, auto_rank=1,
        summary="L-BFGS-B on the knot values with the control bounds",
    ),
    "gd": OptimizerSpec(
        run=lambda obj, z0, s, progress: gradient_descent(obj, z0, s.step_size, s.tol, s.max_iter, progress),
        objective=Objective, knot_spacing=1, memory_bytes=lambda P, N, n_x, n_u: 3 * P * 8, auto_rank=None,
        summary="the paper's Algorithm 1 (projected gradient descent), the reference",
    ),
}

MEMORY_BUDGET = 4 * 2**30


def n_parameters(N: int, n_u: int, spacing: int) -> int:
    """Knot values of the control parameterization: ``n_knots * n_u``."""
    return KnotBasis(N, spacing).knots.size * n_u


def select_method(N: int, n_x: int, n_u: int, spacing: int | None, budget: int = MEMORY_BUDGET) -> str:
    """``auto``: the lowest-ranked registered method whose memory fits ``budget``.

    ``spacing``: the configured knot spacing, or None for each method's own.
    """
    ranked = sorted((spec.auto_rank, name) for name, spec in OPTIMIZERS.items() if spec.auto_rank is not None)
    for _, name in ranked:
        spec = OPTIMIZERS[name]
        P = n_parameters(N, n_u, spacing or spec.knot_spacing)
        if spec.memory_bytes(P, N, n_x, n_u) <= budget:
            return name
    raise ValueError(f"select_method: no registered method fits {budget} bytes for n_x = {n_x}, N = {N}")
