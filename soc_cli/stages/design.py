"""Stage 3, ``soc design``: time-varying LQR and Kalman gains on the ROM -> gains.h5."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..config import Config
from ..errors import ConfigError
from ..executors import Executor
from ..numerics.control.lqg import kalman_gains, lqr_gains
from ..numerics.control.rate import rate_lqr_gains
from ..numerics.control.weights import (degenerate_terminal, performance_weights, pod_state_weight, rom_state_weights,
                                        with_floor)
from ..progress import QUIET, Progress
from .chance import round_attrs
from .common import StageContext, StageOutput, StageResult, naming, run_stage
from .linear import rom_from
from .preflight import check_stage
from .problem import Problem

__all__ = ["run", "check"]

# The config keys behind the quantities of the Riccati recursions (their errors name these).
_KEYS = {
    "R": "design.control_weight", "Q": "C' design.output_weight C", "Q_N": "C' design.terminal_weight C",
    "P_0": "design.initial_cov", "W": "noise.process_cov", "V": "noise.measurement_cov",
}


def control_weight_key(cfg: Config) -> str:
    """The key behind the design's ``R``: its own, or the task's it follows when null."""
    return "design.control_weight" if cfg.design.control_weight is not None else "cost.control_weight"


def check(cfg: Config, problem: Problem) -> None:
    """The design weights are resolved (and checked) with the problem; a task schedule needs a
    task state weight to follow."""
    if cfg.design.weight_schedule == "task" and np.any(problem.Q_y) and not np.max(problem.cost.weights) > 0:
        raise ConfigError(
            "design.weight_schedule: task scales Q_y by the task's state weight w_k / max w, but every "
            "w_k is 0 (cost.transient_weight, cost.hold_weight); use constant or give the task a state weight"
        )
    check_stage(cfg, problem.model, "design")


def p_0(rom, extra: float) -> np.ndarray:
    """The ROM filter's ``P_0``: ``T T' + design.initial_cov I_r`` where rom.h5 has the initial
    spread's image ``T`` (``noise.initial_cov: model``; design.initial_cov then adds isotropic
    uncertainty on top, 0 by default), else ``design.initial_cov I_r`` (docs/design.md)."""
    if rom.initial_factor is None:
        return extra * np.eye(rom.r)
    return rom.initial_cov(0.0) + extra * np.eye(rom.r)


def _compute(ctx: StageContext) -> StageOutput:
    problem = ctx.problem
    rom = rom_from(ctx.read("rom"), problem)
    A, B, C, C_z, r = rom.A, rom.B, rom.C, rom.C_z, rom.r
    m = ctx.model
    # The output weights pulled back to the ROM, and the field's (performance outputs) if any.
    cost = problem.cost
    G = pod_state_weight(rom.pod_basis, cost.state_weight) if rom.pod_basis is not None else None
    Q = rom_state_weights(C, problem.Q_y, problem.Q_f, cost.weights, ctx.cfg.design.weight_schedule,
                          C_z if rom.pod_basis is not None else None, m.n_x, G)
    R, M = problem.R, None
    if rom.D_z is not None and cost.on_performance:
        # the task on the model's performance outputs: Q, R and the cross term from C_z, D_z
        Q, R, M = performance_weights(Q, problem.R, C_z, rom.D_z, cost.performance.weight, cost.w)
    # a degenerate task (unstable modes of the ROM's last step that no weight sees) or a singular R
    Q_N, R, degenerate, floor = degenerate_terminal(A, B, Q[-2], R, M, Q[-1])
    if degenerate is not None:
        Q = Q.copy()
        Q[-1] = Q_N
    Q_task = Q

    def solve(eps: float):
        nonlocal Q
        Q = Q_task.copy() if eps else Q_task
        Q[:-1] += eps * np.eye(r) if eps else 0.0
        return lqr_gains(A, B, Q[:-1], R, Q[-1], M)

    with naming({**_KEYS, "R": control_weight_key(ctx.cfg)}):
        L_u = S_u = None
        if cost.rate_weight is None:
            (L, S), degenerate = with_floor(solve, floor, degenerate)
        else:   # the task's rate weight: the state augmented with the move applied last (rate.py)
            L, L_u, S, S_u = rate_lqr_gains(A, B, Q[:-1], R, Q[-1], M, cost.rate_weight)
        # The filter sees the sensors only: z is a weight, never a measurement. The process noise
        # enters by B_w where the model has disturbance channels (B W B' otherwise).
        K, P = kalman_gains(A, rom.noise_input, C, problem.W, problem.V, p_0(rom, problem.design_initial_cov),
                            measure_first=ctx.cfg.design.measure_initial)
    seconds = ctx.seconds()
    datasets = {
        "L": (L, "time,input,rom"), "K": (K, "time,rom,output"),
        "S": (S, "time,rom,rom"), "P": (P, "time,rom,rom"),
        "Q": (Q, "time,rom,rom"),   # the LQR's state weights, Q[N] = Q_N (an MPC's stage weights)
    }
    if M is not None:   # the task on performance outputs: per-step control weights and the cross term
        datasets["R"] = (R, "time,input,input")
        datasets["M"] = (M, "time,rom,input")
    elif degenerate is not None and R.ndim == 2 and not np.array_equal(R, problem.R):
        datasets["R"] = (np.repeat(R[None], A.shape[0], axis=0), "time,input,input")   # the floored R
    if L_u is not None:  # the rate weight: gains on the move applied last, the cost-to-go's columns of it
        datasets["L_u"] = (L_u, "time,input,input")
        datasets["S_u"] = (S_u, "time,rom_input,input")
        datasets["R_d"] = (cost.rate_weight, "input,input")
    attrs = {"wall_time_s": float(seconds), "model_time_s": ctx.model_seconds(), "rom_order": int(r), "weight_schedule": ctx.cfg.design.weight_schedule,
             "performance_weight": C_z is not None, **round_attrs(problem, "design")}
    weights = "" if ctx.cfg.design.weight_schedule == "constant" else ", sensor weights on the task's schedule"
    if M is not None:
        weights += f", the task's {C_z.shape[1]} performance outputs (Q, R and the cross term from C_z, D_z)"
    elif C_z is not None:
        weights += f", the field weighed through {C_z.shape[1]} performance outputs"
    if L_u is not None:
        weights += ", the rate weight through the move applied last"
    if degenerate is not None:
        attrs["degenerate_task"] = degenerate
    if ctx.cfg.design.measure_initial:
        weights += ", the filter takes y_0"
    summary = (f"design: LQR and Kalman gains on the order-{r} ROM over {A.shape[0]} steps{weights}, "
               f"max |L| {np.abs(L).max():.3g}, {seconds:.2f} s -> {ctx.path}")
    if degenerate is not None:
        summary += f"\n  {degenerate}"
    return StageOutput(datasets, attrs, summary)


def run(cfg: Config, run_dir: str | Path, progress: Progress = QUIET, force: bool = False,
        problem: Problem | None = None, executor: Executor | None = None) -> StageResult:
    """Run the design stage: reads ``rom.h5``, writes ``gains.h5``."""
    return run_stage("design", cfg, run_dir, progress, force, check, _compute, problem, executor)

