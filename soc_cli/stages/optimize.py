"""Stage 1, ``soc optimize``: open-loop trajectory optimization in belief space -> nominal.h5."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import Config
from ..errors import ConfigError, NumericalError
from ..executors import Executor
from ..numerics.cost import TaskCost
from ..numerics.planning import enkf
from ..numerics.planning.belief import BeliefProblem, belief_input_cost, belief_state_cost, release_residuals
from ..numerics.planning.optimize import (MEMORY_BUDGET, OPTIMIZERS, KnotBasis, Settings, n_parameters,
                                 select_method)
from ..progress import QUIET, Progress
from .chance import planning_cost, round_attrs
from .common import StageContext, StageOutput, StageResult, batch_limit, naming, run_stage
from .preflight import check_stage
from .problem import Problem

__all__ = ["run", "check", "plan", "ensemble_noise", "nominal_check", "COST_PARTS"]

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
    check_stage(cfg, problem.model, "optimize")


def ensemble_noise(cfg: Config, problem: Problem) -> enkf.EnsembleNoise:
    """The ensemble's common random numbers, drawn from ``optimize.seed``."""
    rng = np.random.default_rng(cfg.optimize.seed)
    return enkf.draw_noise(rng, cfg.optimize.ensemble_size, problem.N, problem.initial_std,
                           problem.W_sqrt, problem.V_sqrt, initial_factor=problem.initial_factor,
                           disturbance=problem.n_w is not None)


# The realized task cost split four ways (the nominal's here, every Monte Carlo run's in evaluate):
# the state term at t_k and the control term of u_k, each before and within the hold window
# (u_k counts as in the hold when t_k is; it acts over [t_k, t_{k+1})).
COST_PARTS = ("state_transient", "state_hold", "control_transient", "control_hold")
# The deviation the suggested control weight aims the nominal at, as a share of the band: the
# nominal alone uses this much of the band, the rest is left to the noise and the feedback.
_AIM = 0.25


def nominal_check(cost: TaskCost, x: np.ndarray, u: np.ndarray, dt: float) -> dict:
    """How the planned (noise-free) nominal meets the task over the hold window.

    Parameters
    ----------
    cost : TaskCost
    x : (N+1, n_x) noise-free nominal state; ``u (N, n_u)`` its control
    dt : float, seconds per step

    Returns
    -------
    dict (JSON-able)
        ``cost_parts``: the four parts of the task cost on the nominal (:data:`COST_PARTS`);
        ``hold_state_share`` / ``hold_control_share``: the state and control terms' shares of
        the nominal's cost over the hold window (None when that cost is 0); with a band,
        ``max_deviation`` (max over the hold and the states of ``|x - target|``), where it
        occurs (``at_time``, ``at_state``), ``band`` and ``miss`` (``max_deviation - band``,
        positive when the nominal misses the band); ``inputs_at_bounds``: the share of the
        hold's commands on a control bound (None without bounds); ``suggested_control_weight``
        where the nominal misses: the weight that would bring the deviation to a quarter of
        the band if the miss were the control weight's price (see Notes).

    Notes
    -----
    In a scalar model ``x = g u`` aiming at a distance ``D``, the optimum of ``(D - g u)^2 +
    c u^2`` falls short of ``D`` by the share ``a = c / (g^2 + c)``, which is also the state
    term's share of the cost. A weight ``c'`` giving the shortfall ``rho a`` (``rho`` the wanted
    deviation over the one found) is ``c' = c (1 - a) rho / (1 - a rho)``. Rows are visited one
    step at a time (no ``(N+1) x n_x`` temporaries).
    """
    N = u.shape[0]
    hold = cost.hold
    parts = dict.fromkeys(COST_PARTS, 0.0)
    worst, worst_k, worst_i = -1.0, -1, -1
    for k in range(N):
        c = float(cost.control_term(u[k:k + 1])[0])
        s = float(cost.state_term(k + 1, x[k + 1:k + 2])[0])
        parts["control_hold" if hold[k] else "control_transient"] += c
        parts["state_hold" if hold[k + 1] else "state_transient"] += s
    if cost.band is not None:
        for k in np.flatnonzero(hold[1:]) + 1:     # as evaluate's band test: x_0 is given, not planned
            dev = np.abs(x[k] - cost.target)
            i = int(np.argmax(dev))
            if dev[i] > worst:
                worst, worst_k, worst_i = float(dev[i]), int(k), i
    total_hold = parts["state_hold"] + parts["control_hold"]
    out: dict = {
        "cost_parts": parts,
        "hold_state_share": parts["state_hold"] / total_hold if total_hold > 0 else None,
        "hold_control_share": parts["control_hold"] / total_hold if total_hold > 0 else None,
        "control_weight": _scalar(cost.control_weight),
    }
    bounded = cost.u_lower is not None or cost.u_upper is not None
    steps = np.flatnonzero(hold[:N])
    if bounded and steps.size:
        lo = -np.inf if cost.u_lower is None else cost.u_lower
        hi = np.inf if cost.u_upper is None else cost.u_upper
        tol = 1e-9 * np.maximum(1.0, np.abs(u[steps]))
        on = (u[steps] <= lo + tol) | (u[steps] >= hi - tol)
        out["inputs_at_bounds"] = float(on.mean())
    else:
        out["inputs_at_bounds"] = None
    if cost.band is None or worst_k < 0:
        return out
    out.update(band=cost.band, max_deviation=worst, at_time=float(worst_k * dt), at_state=worst_i,
               miss=worst - cost.band)
    weight = out["control_weight"]
    if worst > cost.band and out["hold_state_share"] is not None and weight is not None and weight > 0:
        a = min(max(out["hold_state_share"], 1e-12), 1.0 - 1e-12)
        rho = _AIM * cost.band / worst
        out["suggested_control_weight"] = float(weight * (1.0 - a) * rho / (1.0 - a * rho))
    return out


def _scalar(weight) -> float | None:
    """A control weight as one number (a scalar, or a list or matrix that is a multiple of the
    identity), else None."""
    arr = np.asarray(weight, float)
    if arr.ndim == 0:
        return float(arr)
    flat = np.diag(arr) if arr.ndim == 2 and np.count_nonzero(arr - np.diag(np.diag(arr))) == 0 else arr
    return float(flat.ravel()[0]) if flat.ndim == 1 and np.all(flat == flat.ravel()[0]) else None


def miss_warning(check: dict) -> str | None:
    """The one-line warning when the nominal misses the band over the hold (None when it does
    not, or when the task has no band)."""
    miss = check.get("miss")
    if miss is None or miss <= 0:
        return None
    state, control = check["hold_state_share"], check["hold_control_share"]
    text = (f"the planned nominal misses the band ± {check['band']:.3g} over the hold window by up to "
            f"{miss:.3g} (max |x - target| = {check['max_deviation']:.3g} at t = {check['at_time']:g} s, "
            f"state {check['at_state']})")
    if state is None:
        return text
    weight = "as set" if check["control_weight"] is None else f"= {check['control_weight']:.3g}"
    text += f"; over the hold the state term is {state:.0%} of the nominal's cost and the control term {control:.0%}"
    if control >= state:
        text += f": the control weight dominates (cost.control_weight {weight})"
    else:
        text += f": the state term dominates (cost.control_weight {weight})"
    at_bounds = check.get("inputs_at_bounds")
    if at_bounds:
        text += f"; {at_bounds:.0%} of the hold's commands sit on a control bound (a smaller weight cannot move those)"
    suggested = check.get("suggested_control_weight")
    if suggested is not None:
        text += f"; try cost.control_weight: {float(f'{suggested:.1g}'):g} (an estimate from the shares and the miss)"
    return text


def _compute(ctx: StageContext) -> StageOutput:
    cfg, problem, model = ctx.cfg, ctx.problem, ctx.model
    # the plan's cost: the task's, or its target moved by a round's offset (cost.band_probability)
    opt, cost = cfg.optimize, planning_cost(problem)
    p = plan(cfg, problem)
    spec = OPTIMIZERS[p.method]
    noise = ensemble_noise(cfg, problem)
    x0 = model.initial_state()
    # every rollout of the black box goes through the executor: step calls big enough to pay for
    # it are split by rows over its workers (the rows are independent: the same bits)
    black_box = ctx.executor.spread()
    # (a deterministic model's residuals keep their rollout: the optimum's is the final one below)
    belief = BeliefProblem(black_box, cost, noise, x0, p.max_rollouts, remember=not model.stochastic)
    obj = spec.objective.from_belief(belief, p.basis, opt.fd_step)
    z0 = cost.clip(np.broadcast_to(p.u_init, (p.basis.knots.size, model.n_u)).copy())

    # a line per iteration off a terminal (iterations are few and slow; each shows its cost)
    task = ctx.progress.task("optimize", opt.max_iter, each=True)

    def report(it: int, J: float, gnorm: float) -> None:
        task.update(it, f"cost {J:.6g}" + ("" if not np.isfinite(gnorm) else f" |grad| {gnorm:.3g}"))

    with naming(_KEYS):
        result = spec.run(obj, z0, Settings(opt.max_iter, opt.tol, opt.step_size), report)
    release_residuals()      # the GBs the residuals handed on: the final propagation has no use for them
    # the last accepted iterate (a method may stop without reporting it), and how it stopped
    task.update(result.iterations, f"cost {result.cost:.6g}, "
                + ("converged" if result.converged else result.message))
    task.close()
    if not np.isfinite(result.cost):
        raise NumericalError(
            f"optimize: the cost became non-finite at iteration {result.iterations} "
            "(reduce optimize.step_size or add control bounds)"
        )

    U = obj.controls(result.z)
    final = belief.kept(U)      # the optimum's rollout, where a residual already ran it
    model_steps = obj.model_steps
    if final is None:
        with naming(_KEYS):
            final = enkf.propagate(black_box, U[None], x0, noise, belief_state_cost(cost, model.n_x),
                                   cost.control_term, keep_first=True,
                                   input_cost=belief_input_cost(cost, black_box, U[None]))
        model_steps += final.model_steps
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
    check = nominal_check(problem.cost, final.x, U, model.dt)   # against the task itself
    warnings = [w for w in (miss_warning(check),) if w is not None]
    for w in warnings:
        ctx.progress.note(f"soc optimize: warning: {w}")
    if cfg.cost.band_probability is not None and problem.round is None:
        ctx.progress.note("soc optimize: note: cost.band_probability is planned for by `soc run` (rounds of "
                          "optimize, identify and design); this nominal is planned on the task's own target")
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
        "model_time_s": ctx.model_seconds(),
        "dt": model.dt,
        "cost_resolved": json.dumps(problem.cost_settings),
        "nominal_check": json.dumps(check, allow_nan=False),
        "warnings": json.dumps(warnings),
        **round_attrs(problem, "optimize"),
    }
    summary = (
        f"optimize: {p.method}, {result.iterations} iterations "
        f"({'converged' if result.converged else result.message}), cost {result.cost_history[0]:.6g} -> "
        f"{final.cost[0]:.6g}, {model_steps:,} model steps, {seconds:.1f} s -> {ctx.path}"
    )
    if check["hold_state_share"] is not None:
        summary += (f"\n  nominal over the hold: state term {check['hold_state_share']:.0%}, control term "
                    f"{check['hold_control_share']:.0%} of its cost"
                    + ("" if check.get("miss") is None else
                       f"; max |x - target| {check['max_deviation']:.3g} against the band ± {check['band']:.3g}"
                       + (" (MISSES the band)" if check["miss"] > 0 else "")))
    return StageOutput(datasets, attrs, summary, seed=opt.seed)


def run(cfg: Config, run_dir: str | Path, progress: Progress = QUIET, force: bool = False,
        problem: Problem | None = None, executor: Executor | None = None) -> StageResult:
    """Run the optimize stage and write ``nominal.h5`` into ``run_dir`` (created if needed)."""
    return run_stage("optimize", cfg, run_dir, progress, force, check, _compute, problem, executor)

