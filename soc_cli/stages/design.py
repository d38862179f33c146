"""Stage 3, ``soc design``: time-varying LQR and Kalman gains on the ROM -> gains.h5."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..artifacts import FILENAMES, write_artifact
from ..config import Config, resolve_matrix
from ..numerics.lqg import kalman_gains, lqr_gains
from ..progress import QUIET, Progress
from .common import StageResult, expect_shapes, load_upstream, prepare_run_dir, provenance

__all__ = ["run_design", "design_weights"]


def design_weights(cfg: Config, n_u: int, n_y: int):
    """``(Q_y, R, Q_f, W, V)`` from the design and noise sections (validated)."""
    Q_y = resolve_matrix(cfg.design.output_weight, n_y, "design.output_weight", definite="psd")
    R = resolve_matrix(cfg.design.control_weight, n_u, "design.control_weight", definite="pd")
    Q_f = resolve_matrix(cfg.design.terminal_weight, n_y, "design.terminal_weight", definite="psd")
    W = resolve_matrix(cfg.noise.process_cov, n_u, "noise.process_cov", definite="psd")
    V = resolve_matrix(cfg.noise.measurement_cov, n_y, "noise.measurement_cov", definite="pd")
    return Q_y, R, Q_f, W, V


def run_design(cfg: Config, run_dir: str | Path, progress: Progress = QUIET) -> StageResult:
    """Run the design stage: reads ``rom.h5``, writes ``gains.h5``."""
    t0 = time.perf_counter()
    run_dir = prepare_run_dir(run_dir)
    up = load_upstream(cfg, run_dir, "design")
    rom = up["rom"]
    A, B, C = (np.asarray(rom[k], float) for k in ("A", "B", "C"))
    n_y, r = C.shape[1], C.shape[2]
    n_u = B.shape[2]
    expect_shapes(rom, {"A": (cfg.horizon.steps, r, r)}, "horizon.steps")
    Q_y, R, Q_f, W, V = design_weights(cfg, n_u, n_y)
    # Q_k = C_k' Q_y C_k (k < N), Q_N = C_N' Q_f C_N: the output weights pulled back to the ROM.
    Q = np.swapaxes(C[:-1], 1, 2) @ Q_y @ C[:-1]
    Q_N = C[-1].T @ Q_f @ C[-1]
    L, S = lqr_gains(A, B, Q, R, Q_N)
    K, P = kalman_gains(A, B, C, W, V, cfg.design.initial_cov * np.eye(r))
    seconds = time.perf_counter() - t0
    path = run_dir / FILENAMES["gains"]
    datasets = {
        "L": (L, "time,input,rom"), "K": (K, "time,rom,output"),
        "S": (S, "time,rom,rom"), "P": (P, "time,rom,rom"),
    }
    attrs = {"wall_time_s": float(seconds), "rom_order": int(r)}
    write_artifact(path, "gains", datasets, attrs, provenance(cfg, "design", up, None))
    summary = (f"design: LQR and Kalman gains on the order-{r} ROM over {A.shape[0]} steps, "
               f"max |L| {np.abs(L).max():.3g}, {seconds:.2f} s -> {path}")
    return StageResult(path, summary, seconds)
