"""Stage 3, ``soc design``: time-varying LQR and Kalman gains on the ROM -> gains.h5."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..config import Config
from ..errors import ConfigError
from ..executors import Executor
from ..numerics.control.lqg import kalman_gains, lqr_gains
from ..progress import QUIET, Progress
from .common import StageContext, StageOutput, StageResult, expect_shapes, naming, run_stage
from .problem import Problem

__all__ = ["run_design", "run", "check", "state_weights"]

# The config keys behind the quantities of the Riccati recursions (their errors name these).
_KEYS = {
    "R": "design.control_weight", "Q": "C' design.output_weight C", "Q_N": "C' design.terminal_weight C",
    "P_0": "design.initial_cov", "W": "noise.process_cov", "V": "noise.measurement_cov",
}


def check(cfg: Config, problem: Problem) -> None:
    """The design weights are resolved (and checked) with the problem; a task schedule needs a
    task state weight to follow."""
    if cfg.design.weight_schedule == "task" and not np.max(problem.cost.weights) > 0:
        raise ConfigError(
            "design.weight_schedule: task scales Q_y by the task's state weight w_k / max w, but every "
            "w_k is 0 (cost.transient_weight, cost.hold_weight); use constant or give the task a state weight"
        )


def state_weights(C: np.ndarray, Q_y: np.ndarray, Q_f: np.ndarray, w: np.ndarray, schedule: str,
                  C_z: np.ndarray | None = None, n_x: int | None = None) -> np.ndarray:
    """The ROM's LQR state weights ``Q[k]`` (k < N) and ``Q[N] = Q_N``, shape (N+1, r, r).

    Sensors: ``Q_k = s_k C_k' Q_y C_k``, ``Q_N = s_N C_N' Q_f C_N`` with ``s_k = 1``
    (``schedule = "constant"``, DESIGN.md "Conventions of the linear stages") or
    ``s_k = w_k / max w`` (``"task"``), ``w`` (N+1,) the task's state weight. Performance outputs
    ``z = U' dx`` (``C_z`` (N+1, r_z, r), U orthonormal) add the task's own weight on the field,
    ``w_k mean_i dx_i^2 ~ (w_k / n_x) ||z_k||^2``: ``+ (w_k / n_x) C_z,k' C_z,k`` at every k.
    """
    Ct = np.swapaxes(C, 1, 2)
    Q = np.empty((C.shape[0], C.shape[2], C.shape[2]))
    Q[:-1] = Ct[:-1] @ Q_y @ C[:-1]
    Q[-1] = Ct[-1] @ Q_f @ C[-1]
    if schedule == "task":
        Q *= (w / np.max(w))[:, None, None]
    elif schedule != "constant":
        raise ValueError(f"state_weights: schedule must be 'constant' or 'task', found {schedule!r}")
    if C_z is not None:
        Q += (w / n_x)[:, None, None] * (np.swapaxes(C_z, 1, 2) @ C_z)
    return Q


def _compute(ctx: StageContext) -> StageOutput:
    problem = ctx.problem
    rom = ctx.read("rom")
    A, B, C = (np.asarray(rom[k], float) for k in ("A", "B", "C"))
    r = C.shape[2]
    m = ctx.model
    expect_shapes(rom, {"A": (ctx.cfg.horizon.steps, r, r), "B": (ctx.cfg.horizon.steps, r, m.n_u),
                        "C": (ctx.cfg.horizon.steps + 1, m.n_y, r)}, "the config and the model")
    C_z = None
    if "C_z" in rom:
        C_z = np.asarray(rom["C_z"], float)
        n_z = C_z.shape[1] if C_z.ndim == 3 else -1
        expect_shapes(rom, {"C_z": (ctx.cfg.horizon.steps + 1, n_z, r)}, "rom.h5's C")
    # The output weights pulled back to the ROM, and the field's (performance outputs) if any.
    Q = state_weights(C, problem.Q_y, problem.Q_f, problem.cost.weights, ctx.cfg.design.weight_schedule,
                      C_z, m.n_x)
    with naming(_KEYS):
        L, S = lqr_gains(A, B, Q[:-1], problem.R, Q[-1])
        # The filter sees the sensors only: z is a weight, never a measurement.
        K, P = kalman_gains(A, B, C, problem.W, problem.V, problem.design_initial_cov * np.eye(r))
    seconds = ctx.seconds()
    datasets = {
        "L": (L, "time,input,rom"), "K": (K, "time,rom,output"),
        "S": (S, "time,rom,rom"), "P": (P, "time,rom,rom"),
        "Q": (Q, "time,rom,rom"),   # the LQR's state weights, Q[N] = Q_N (an MPC's stage weights)
    }
    attrs = {"wall_time_s": float(seconds), "rom_order": int(r), "weight_schedule": ctx.cfg.design.weight_schedule,
             "performance_weight": C_z is not None}
    weights = "" if ctx.cfg.design.weight_schedule == "constant" else ", sensor weights on the task's schedule"
    if C_z is not None:
        weights += f", the field weighed through {C_z.shape[1]} performance outputs"
    summary = (f"design: LQR and Kalman gains on the order-{r} ROM over {A.shape[0]} steps{weights}, "
               f"max |L| {np.abs(L).max():.3g}, {seconds:.2f} s -> {ctx.path}")
    return StageOutput(datasets, attrs, summary)


def run(cfg: Config, run_dir: str | Path, progress: Progress = QUIET, force: bool = False,
        problem: Problem | None = None, executor: Executor | None = None) -> StageResult:
    """Run the design stage: reads ``rom.h5``, writes ``gains.h5``."""
    return run_stage("design", cfg, run_dir, progress, force, check, _compute, problem, executor)


run_design = run
