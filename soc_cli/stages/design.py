"""Stage 3, ``soc design``: time-varying LQR and Kalman gains on the ROM -> gains.h5."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..artifacts import write_artifact
from ..config import Config
from ..numerics.lqg import kalman_gains, lqr_gains
from ..progress import QUIET, Progress
from .common import StageContext, StageResult, expect_shapes, naming, run_stage
from .problem import Problem

__all__ = ["run_design", "run", "check"]

# The config keys behind the quantities of the Riccati recursions (their errors name these).
_KEYS = {
    "R": "design.control_weight", "Q": "C' design.output_weight C", "Q_N": "C' design.terminal_weight C",
    "P_0": "design.initial_cov", "W": "noise.process_cov", "V": "noise.measurement_cov",
}


def check(cfg: Config, problem: Problem) -> None:
    """The design weights are resolved (and checked) with the problem; nothing else to check."""


def _compute(ctx: StageContext) -> StageResult:
    problem = ctx.problem
    rom = ctx.read("rom")
    A, B, C = (np.asarray(rom[k], float) for k in ("A", "B", "C"))
    r = C.shape[2]
    m = ctx.model
    expect_shapes(rom, {"A": (ctx.cfg.horizon.steps, r, r), "B": (ctx.cfg.horizon.steps, r, m.n_u),
                        "C": (ctx.cfg.horizon.steps + 1, m.n_y, r)}, "the config and the model")
    # Q_k = C_k' Q_y C_k (k < N), Q_N = C_N' Q_f C_N: the output weights pulled back to the ROM.
    Q = np.swapaxes(C[:-1], 1, 2) @ problem.Q_y @ C[:-1]
    Q_N = C[-1].T @ problem.Q_f @ C[-1]
    with naming(_KEYS):
        L, S = lqr_gains(A, B, Q, problem.R, Q_N)
        K, P = kalman_gains(A, B, C, problem.W, problem.V, problem.design_initial_cov * np.eye(r))
    seconds = ctx.seconds()
    datasets = {
        "L": (L, "time,input,rom"), "K": (K, "time,rom,output"),
        "S": (S, "time,rom,rom"), "P": (P, "time,rom,rom"),
    }
    attrs = {"wall_time_s": float(seconds), "rom_order": int(r)}
    path = write_artifact(ctx.path, "gains", datasets, attrs, ctx.provenance(None))
    summary = (f"design: LQR and Kalman gains on the order-{r} ROM over {A.shape[0]} steps, "
               f"max |L| {np.abs(L).max():.3g}, {seconds:.2f} s -> {path}")
    return StageResult(path, summary, seconds)


def run(cfg: Config, run_dir: str | Path, progress: Progress = QUIET, force: bool = False,
        problem: Problem | None = None) -> StageResult:
    """Run the design stage: reads ``rom.h5``, writes ``gains.h5``."""
    return run_stage("design", cfg, run_dir, progress, force, check, _compute, problem)


run_design = run
