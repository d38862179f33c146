"""Stage 1, ``soc optimize``: open-loop trajectory optimization in belief space -> nominal.h5."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..artifacts import write_artifact
from ..config import Config
from ..errors import ConfigError, NumericalError
from ..executors import Executor
from ..numerics.planning import enkf
from ..numerics.planning.belief import BeliefProblem, belief_input_cost, belief_state_cost
from ..numerics.planning.optimize import (MEMORY_BUDGET, OPTIMIZERS, KnotBasis, Settings, n_parameters,
                                 select_method)
from ..progress import QUIET, Progress
from .common import StageContext, StageResult, batch_limit, naming, run_stage
from .problem import Problem

__all__ = ["run", "check", "plan", "ensemble_noise"]

# The config keys behind the quantities the EnKF and the optimizers name in their errors.
_KEYS = {"V": "noise.measurement_cov", "W": "noise.process_cov"}


@dataclass(frozen=True)
class Plan:
    """How the optimize stage will run: the method, its parameterization, the initial guess."""

    method: str
    basis: KnotBasis
    u_init: np.ndarray
    max_rollouts: int       # rollouts per model.step call


def plan(cfg: Config, problem: Problem) -> Plan:
    """The method (``auto`` resolved), the knots and the initial guess, or a ConfigError."""
    opt = cfg.optimize
    model = problem.model
    N = cfg.horizon.steps
    method = opt.method
    if method == "auto":
        try:
            method = select_method(N, model.n_x, model.n_u, opt.knot_spacing, budget=MEMORY_BUDGET)
        except ValueError:
            raise ConfigError(f"optimize.method: auto: no registered method fits {MEMORY_BUDGET / 2**30:.0f} GiB "
                              f"for n_x = {model.n_x}, N = {N}; raise optimize.knot_spacing") from None
    spec = OPTIMIZERS[method]
    spacing = opt.knot_spacing or spec.knot_spacing
    if spacing >= N:
        raise ConfigError(f"optimize.knot_spacing: must be below horizon.steps = {N}, got {spacing}")
    need = spec.memory_bytes(n_parameters(N, model.n_u, spacing), N, model.n_x, model.n_u)
    if need > MEMORY_BUDGET:
        raise ConfigError(
            f"optimize.method: {method} would hold {need / 2**30:.1f} GiB (limit {MEMORY_BUDGET / 2**30:.0f} GiB) "
            f"for n_x = {model.n_x}; use method: auto, or a larger optimize.knot_spacing"
        )
    u_init = np.asarray(opt.initial_control, float)
    if u_init.ndim == 1 and u_init.shape != (model.n_u,):
        raise ConfigError(f"optimize.initial_control: expected a scalar or a list of {model.n_u}, got {u_init.size}")
    return Plan(method, KnotBasis(N, spacing), u_init, batch_limit(opt.batch_size, model.n_x, "optimize.batch_size"))


def check(cfg: Config, problem: Problem) -> None:
    """Every check of the optimize settings that needs only the config and the model."""
    plan(cfg, problem)


def ensemble_noise(cfg: Config, problem: Problem) -> enkf.EnsembleNoise:
    """The ensemble's common random numbers, drawn from ``optimize.seed``."""
    rng = np.random.default_rng(cfg.optimize.seed)
    return enkf.draw_noise(rng, cfg.optimize.ensemble_size, problem.N, problem.initial_std,
                           problem.W_sqrt, problem.V_sqrt)


def _compute(ctx: StageContext) -> StageResult:
    cfg, problem, model = ctx.cfg, ctx.problem, ctx.model
    opt, cost = cfg.optimize, problem.cost
    p = plan(cfg, problem)
    spec = OPTIMIZERS[p.method]
    noise = ensemble_noise(cfg, problem)
    x0 = model.initial_state()
    # every rollout of the black box goes through the executor: step calls big enough to pay for
    # it are split by rows over its workers (the rows are independent: the same bits)
    black_box = ctx.executor.spread()
    belief = BeliefProblem(black_box, cost, noise, x0, p.max_rollouts)
    obj = spec.objective.from_belief(belief, p.basis, opt.fd_step)
    z0 = cost.clip(np.broadcast_to(p.u_init, (p.basis.knots.size, model.n_u)).copy())

    task = ctx.progress.task("optimize", opt.max_iter)

    def report(it: int, J: float, gnorm: float) -> None:
        task.update(it, f"cost {J:.6g}" + ("" if not np.isfinite(gnorm) else f" |grad| {gnorm:.3g}"))

    with naming(_KEYS):
        result = spec.run(obj, z0, Settings(opt.max_iter, opt.tol, opt.step_size), report)
    task.close()
    if not np.isfinite(result.cost):
        raise NumericalError(
            f"optimize: the cost became non-finite at iteration {result.iterations} "
            "(reduce optimize.step_size or add control bounds)"
        )

    U = obj.controls(result.z)
    with naming(_KEYS):
        final = enkf.propagate(black_box, U[None], x0, noise, belief_state_cost(cost, model.n_x),
                               cost.control_term, keep_first=True,
                               input_cost=belief_input_cost(cost, black_box, U[None]))
    model_steps = obj.model_steps + final.model_steps
    y = model.observe(final.x)
    datasets = {
        "u": (U, "time,input"),
        "x": (final.x, "time,state"),
        "y": (y, "time,output"),
        "belief_mean": (final.mean, "time,state"),
        "belief_std": (final.std, "time,state"),
        "cost_history": (result.cost_history, "iteration"),
        "steps_history": (result.steps_history, "iteration"),
        "knots": (p.basis.knots, "knot"),
    }
    seconds = ctx.seconds()
    attrs = {
        "cost": float(final.cost[0]),
        "iterations": int(result.iterations),
        "converged": bool(result.converged),
        "message": result.message,
        "method": p.method,
        "method_setting": opt.method,
        "knot_spacing": int(p.basis.spacing),
        "model_steps": int(model_steps),
        "wall_time_s": float(seconds),
        "dt": model.dt,
        "cost_resolved": json.dumps(problem.cost_settings),
    }
    path = write_artifact(ctx.path, "nominal", datasets, attrs, ctx.provenance(opt.seed))
    summary = (
        f"optimize: {p.method}, {result.iterations} iterations "
        f"({'converged' if result.converged else result.message}), cost {result.cost_history[0]:.6g} -> "
        f"{final.cost[0]:.6g}, {model_steps:,} model steps, {seconds:.1f} s -> {path}"
    )
    return StageResult(path, summary, seconds)


def run(cfg: Config, run_dir: str | Path, progress: Progress = QUIET, force: bool = False,
        problem: Problem | None = None, executor: Executor | None = None) -> StageResult:
    """Run the optimize stage and write ``nominal.h5`` into ``run_dir`` (created if needed)."""
    return run_stage("optimize", cfg, run_dir, progress, force, check, _compute, problem, executor)

