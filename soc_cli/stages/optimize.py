"""Stage 1, ``soc optimize``: open-loop trajectory optimization in belief space -> nominal.h5."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from ..artifacts import FILENAMES, write_artifact
from ..config import Config, resolve_diagonal
from ..errors import ConfigError, NumericalError
from ..models import CheckedModel, build_model
from ..numerics import enkf
from ..numerics.optimize import KnotBasis, Objective, ResidualObjective, gauss_newton, gradient_descent, lbfgsb
from ..progress import QUIET, Progress
from .common import StageResult, batch_limit, cost_settings, matrix_sqrt, prepare_run_dir, provenance, resolve_cost

__all__ = ["run_optimize", "make_evaluator", "belief_setup", "belief_state_cost", "check_optimize_settings"]

DEFAULT_KNOT_SPACING = {"gd": 1, "lbfgsb": 10, "gauss_newton": 10, "auto": 10}
GAUSS_NEWTON_BYTES = 4 * 2**30


def belief_setup(cfg: Config, model: CheckedModel):
    """The cost, the ensemble's common random numbers and the initial mean of a config."""
    cost = resolve_cost(cfg, model)
    N = cfg.horizon.steps
    rng = np.random.default_rng(cfg.optimize.seed)
    initial_std = np.sqrt(resolve_diagonal(cfg.noise.initial_cov, model.n_x, "noise.initial_cov"))
    W_sqrt = matrix_sqrt(cfg.noise.process_cov, model.n_u, "noise.process_cov")
    V_sqrt = matrix_sqrt(cfg.noise.measurement_cov, model.n_y, "noise.measurement_cov")
    noise = enkf.draw_noise(rng, cfg.optimize.ensemble_size, N, initial_std, W_sqrt, V_sqrt)
    return cost, noise, model.initial_state()


def make_evaluator(model: CheckedModel, cost, noise, x0: np.ndarray, max_rollouts: int,
                   residuals: bool = False):
    """``(U (C, N, n_u), start (C,)) -> (cost (C,), model_steps)``, chunked over candidates.

    With ``residuals=True`` it returns the residual vectors ``(C, n_r)`` whose squared norm is
    the cost (:func:`cost_residuals`) instead. Every chunk carries candidate 0 along (its
    prefix is what the others copy), so a chunk of ``c`` candidates runs ``c + 1`` belief
    rollouts of ``m + 1`` trajectories each.
    """
    per_candidate = noise.m + 1
    chunk = max(1, max_rollouts // per_candidate - 1)
    state_cost = belief_state_cost(cost, model.n_x)

    def run(U: np.ndarray, start: np.ndarray) -> tuple[np.ndarray, int]:
        res = enkf.propagate(model, U, x0, noise, state_cost, cost.control_term, start, keep_all=residuals)
        out = cost_residuals(cost, res.means, res.traces, U) if residuals else res.cost
        return out, res.model_steps

    def evaluate(U: np.ndarray, start: np.ndarray) -> tuple[np.ndarray, int]:
        C = U.shape[0]
        if C == 1:
            return run(U, start)
        parts, steps = [], 0
        for lo in range(1, C, chunk):
            idx = np.concatenate([[0], np.arange(lo, min(C, lo + chunk))])
            out, s = run(U[idx], start[idx])
            parts.append(out if lo == 1 else out[1:])
            steps += s
        return np.concatenate(parts), steps

    return evaluate


def cost_residuals(cost, means: np.ndarray, traces: np.ndarray, U: np.ndarray) -> np.ndarray:
    """Residuals ``r`` with ``||r||^2 = J``: ``(C, N n_x + N + N n_u)``.

    ``sqrt(w_k / n_x) (mu_k - target)``, ``sqrt(covariance_weight tr(Sigma_k) / n_x)`` and
    ``sqrt(control_weight) u_k``.
    """
    C, N, n_x = means.shape
    state = (np.sqrt(cost.weights[1:] / n_x)[None, :, None] * (means - cost.target)).reshape(C, -1)
    cov = np.sqrt(cost.covariance_weight * np.maximum(traces, 0.0) / n_x)
    ctrl = np.sqrt(cost.control_weight) * U.reshape(C, -1)
    return np.concatenate([state, cov, ctrl], axis=1)


def belief_state_cost(cost, n_x: int):
    """The belief-state part of the cost at time k: mean term plus the covariance term."""

    def state_cost(k: int, mu: np.ndarray, trace: np.ndarray) -> np.ndarray:
        return cost.state_term(k, mu) + cost.covariance_weight * trace / n_x

    return state_cost


def gauss_newton_bytes(basis: KnotBasis, model: CheckedModel) -> int:
    """Memory of the residual Jacobian, (parameters + 1) x N (n_x + 1 + n_u) floats, and its
    assembly from chunks (twice)."""
    return 2 * (basis.knots.size * model.n_u + 1) * basis.N * (model.n_x + 1 + model.n_u) * 8


def check_optimize_settings(cfg: Config, model: CheckedModel) -> tuple[KnotBasis, np.ndarray, str]:
    """The control parameterization, the initial guess and the method to use, or a ConfigError.

    ``method: auto`` is ``gauss_newton`` when its residual Jacobian fits the memory budget and
    ``lbfgsb`` (memory ``m n_x``) otherwise.
    """
    opt = cfg.optimize
    N = cfg.horizon.steps
    if N < 2:
        raise ConfigError("horizon.steps: must be at least 2")
    spacing = opt.knot_spacing or DEFAULT_KNOT_SPACING[opt.method]
    if spacing >= N:
        raise ConfigError(f"optimize.knot_spacing: must be below horizon.steps = {N}, got {spacing}")
    u_init = np.asarray(opt.initial_control, float)
    if u_init.ndim == 1 and u_init.shape != (model.n_u,):
        raise ConfigError(f"optimize.initial_control: expected a scalar or a list of {model.n_u}, got {u_init.size}")
    basis = KnotBasis(N, spacing)
    batch_limit(opt.batch_size, model.n_x, "optimize.batch_size")
    method = opt.method
    fits = gauss_newton_bytes(basis, model) <= GAUSS_NEWTON_BYTES
    if method == "auto":
        method = "gauss_newton" if fits else "lbfgsb"
    elif method == "gauss_newton" and not fits:
        raise ConfigError(
            f"optimize.method: gauss_newton would hold {gauss_newton_bytes(basis, model) / 2**30:.1f} GiB of "
            f"residual Jacobian (limit {GAUSS_NEWTON_BYTES / 2**30:.0f} GiB) for n_x = {model.n_x}; use "
            "method: lbfgsb or auto (memory m n_x), or a larger optimize.knot_spacing"
        )
    return basis, u_init, method


def run_optimize(cfg: Config, run_dir: str | Path, progress: Progress = QUIET) -> StageResult:
    """Run the optimize stage and write ``nominal.h5`` into ``run_dir``."""
    t0 = time.perf_counter()
    run_dir = prepare_run_dir(run_dir)
    model = build_model(cfg.model)
    opt = cfg.optimize
    cost, noise, x0 = belief_setup(cfg, model)
    basis, u_init, method = check_optimize_settings(cfg, model)
    z0 = cost.clip(np.broadcast_to(u_init, (basis.knots.size, model.n_u)).copy())
    limit = batch_limit(opt.batch_size, model.n_x, "optimize.batch_size")
    if method == "gauss_newton":
        obj = ResidualObjective(make_evaluator(model, cost, noise, x0, limit, residuals=True), basis, model.n_u,
                                opt.fd_step, cost.u_lower, cost.u_upper)
    else:
        obj = Objective(make_evaluator(model, cost, noise, x0, limit), basis, model.n_u, opt.fd_step,
                        cost.u_lower, cost.u_upper)

    task = progress.task("optimize", opt.max_iter)

    def report(it: int, J: float, gnorm: float) -> None:
        info = f"cost {J:.6g}" + ("" if not np.isfinite(gnorm) else f" |grad| {gnorm:.3g}")
        task.update(it, info)

    if method == "gd":
        result = gradient_descent(obj, z0, opt.step_size, opt.tol, opt.max_iter, report)
    elif method == "gauss_newton":
        result = gauss_newton(obj, z0, opt.tol, opt.max_iter, report)
    else:
        result = lbfgsb(obj, z0, opt.tol, opt.max_iter, report)
    task.close()
    if not np.isfinite(result.cost):
        raise NumericalError(
            f"optimize: the cost became non-finite at iteration {result.iterations} "
            "(reduce optimize.step_size or add control bounds)"
        )

    U = obj.controls(result.z)
    final = enkf.propagate(model, U[None], x0, noise, belief_state_cost(cost, model.n_x),
                           cost.control_term, keep_first=True)
    model_steps = obj.model_steps + final.model_steps
    y = model.observe(final.x)
    path = run_dir / FILENAMES["nominal"]
    datasets = {
        "u": (U, "time,input"),
        "x": (final.x, "time,state"),
        "y": (y, "time,output"),
        "belief_mean": (final.mean, "time,state"),
        "belief_std": (final.std, "time,state"),
        "cost_history": (result.cost_history, "iteration"),
        "steps_history": (result.steps_history, "iteration"),
        "knots": (basis.knots, "knot"),
    }
    seconds = time.perf_counter() - t0
    attrs = {
        "cost": float(final.cost[0]),
        "iterations": int(result.iterations),
        "converged": bool(result.converged),
        "message": result.message,
        "method": method,
        "method_setting": opt.method,
        "knot_spacing": int(basis.spacing),
        "model_steps": int(model_steps),
        "wall_time_s": float(seconds),
        "dt": model.dt,
        "cost_resolved": json.dumps(cost_settings(cfg, model)),
    }
    write_artifact(path, "nominal", datasets, attrs, provenance(cfg, "optimize", {}, opt.seed))
    summary = (
        f"optimize: {method}, {result.iterations} iterations "
        f"({'converged' if result.converged else result.message}), cost {result.cost_history[0]:.6g} -> "
        f"{final.cost[0]:.6g}, {model_steps:,} model steps, {seconds:.1f} s -> {path}"
    )
    return StageResult(path, summary, seconds)
