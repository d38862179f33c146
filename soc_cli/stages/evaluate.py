"""Stage 4, ``soc evaluate``: Monte Carlo on the true black box -> evaluation.h5, summary.json,
report.md, figures/."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from ..artifacts import FILENAMES, write_artifact, write_text_atomic
from ..config import Config, resolve_diagonal
from ..errors import ConfigError
from ..models import build_model
from ..numerics.linearize import jacobians
from ..numerics.lqg import kalman_gains, lqr_gains
from ..numerics.montecarlo import LQGController, MonteCarloStats, OpenLoop, simulate
from ..progress import QUIET, Progress
from .common import (StageResult, batch_limit, cost_settings, expect_shapes, load_upstream, matrix_sqrt,
                     prepare_run_dir, provenance, resolve_cost)
from .design import design_weights

__all__ = ["run_evaluate", "summary_dict", "check_evaluate_settings"]


def _oracle(model, nominal, cost, cfg: Config, W, V, R):
    """Full-order LQG on the finite-difference linearization along the nominal."""
    x, u = np.asarray(nominal["x"]), np.asarray(nominal["u"])
    A, B, C, steps = jacobians(model, x, u)
    n_x = model.n_x
    eye = np.eye(n_x)
    # The task's own state weight on the whole state: w_k mean_i dx_i^2 = dx' (w_k / n_x) I dx.
    Q = cost.weights[:-1, None, None] * eye / n_x
    Q_N = cost.weights[-1] * eye / n_x
    L, _ = lqr_gains(A, B, Q, R, Q_N)
    P_0 = np.diag(resolve_diagonal(cfg.noise.initial_cov, n_x, "noise.initial_cov"))
    K, _ = kalman_gains(A, B, C, W, V, P_0)
    return LQGController(A, B, C, L, K), steps


def summary_dict(cfg: Config, stats: dict[str, MonteCarloStats], rom, timing: dict[str, float]) -> dict:
    """The machine-readable headline metrics (DESIGN.md "summary.json")."""
    controllers = {}
    for name, st in stats.items():
        controllers[name] = {
            "expected_cost": float(st.cost.mean()),
            "cost_std": float(st.cost.std(ddof=1)) if st.cost.size > 1 else 0.0,
            "in_band_fraction": None if st.in_band is None else float(st.in_band.mean()),
            "rms_error": st.rms_error,
        }
    return {
        "controllers": controllers,
        "rom": {"order": int(np.max(rom["order"])), "markov_rel_error": float(rom.attrs["markov_rel_error"])},
        "runs": cfg.evaluate.runs,
        "seed": cfg.evaluate.seed,
        "timing_s": timing,
    }


def check_evaluate_settings(cfg: Config, model) -> None:
    """Refuse an oracle too large to form (it needs n_x x n_x matrices at every step)."""
    ev = cfg.evaluate
    batch_limit(ev.batch_size, model.n_x, "evaluate.batch_size")
    if "oracle" in ev.controllers and model.n_x > ev.oracle_max_states:
        raise ConfigError(
            f"evaluate.controllers: the oracle forms {model.n_x} x {model.n_x} matrices at every step; "
            f"n_x = {model.n_x} is above evaluate.oracle_max_states = {ev.oracle_max_states} "
            "(drop oracle, or raise the limit if memory allows)"
        )


def run_evaluate(cfg: Config, run_dir: str | Path, progress: Progress = QUIET) -> StageResult:
    """Run the evaluate stage: reads nominal.h5, rom.h5, gains.h5; writes evaluation.h5,
    summary.json, report.md and figures/."""
    t0 = time.perf_counter()
    run_dir = prepare_run_dir(run_dir)
    up = load_upstream(cfg, run_dir, "evaluate")
    nominal, rom, gains = up["nominal"], up["rom"], up["gains"]
    model = build_model(cfg.model)
    ev = cfg.evaluate
    check_evaluate_settings(cfg, model)
    N = cfg.horizon.steps
    n_x, n_u, n_y = model.n_x, model.n_u, model.n_y
    r = np.shape(rom["A"])[1]
    expect_shapes(nominal, {"u": (N, n_u), "x": (N + 1, n_x), "y": (N + 1, n_y)}, "the config and the model")
    expect_shapes(rom, {"A": (N, r, r), "B": (N, r, n_u), "C": (N + 1, n_y, r)}, "the config and the model")
    expect_shapes(gains, {"L": (N, n_u, r), "K": (N + 1, r, n_y)}, "rom.h5 and the model")
    cost = resolve_cost(cfg, model)
    _, R, _, W, V = design_weights(cfg, model.n_u, model.n_y)
    W_sqrt = matrix_sqrt(cfg.noise.process_cov, model.n_u, "noise.process_cov")
    V_sqrt = matrix_sqrt(cfg.noise.measurement_cov, model.n_y, "noise.measurement_cov")
    initial_std = np.sqrt(resolve_diagonal(cfg.noise.initial_cov, model.n_x, "noise.initial_cov"))
    x_nom, u_nom, y_nom = (np.asarray(nominal[k], float) for k in ("x", "u", "y"))
    # Per run the batch holds a few state-sized arrays; the budget bounds their total.
    batch = batch_limit(ev.batch_size, model.n_x, "evaluate.batch_size")

    stats: dict[str, MonteCarloStats] = {}
    for name in ev.controllers:
        extra_steps = 0
        if name == "closed_loop":
            ctrl = LQGController(*(np.asarray(a, float) for a in (rom["A"], rom["B"], rom["C"], gains["L"], gains["K"])))
        elif name == "open_loop":
            ctrl = OpenLoop(model.n_u)
        else:
            ctrl, extra_steps = _oracle(model, nominal, cost, cfg, W, V, R)
        task = progress.task(name, ev.runs)
        st = simulate(model, ctrl, x_nom, u_nom, y_nom, cost, ev.runs, ev.seed, initial_std, W_sqrt, V_sqrt,
                      batch, progress=task.update)
        task.close()
        st.model_steps += extra_steps
        stats[name] = st

    seconds = time.perf_counter() - t0
    datasets = {}
    for name, st in stats.items():
        group = {
            "state_mean": (x_nom + st.error_mean, "time,state"),
            "state_std": (st.error_std, "time,state"),
            "error_mean": (st.error_mean, "time,state"),
            "error_std": (st.error_std, "time,state"),
            "first_run_error": (st.first_run_error, "time,state"),
            "control_mean": (st.control_mean, "time,input"),
            "control_std": (st.control_std, "time,input"),
            "cost": (st.cost, "run"),
        }
        if st.in_band is not None:
            group["in_band"] = (st.in_band, "run")
        datasets[name] = group
    t_grid = np.arange(N + 1) * model.dt
    coords = model.coords if model.coords is not None else np.arange(model.n_x, dtype=float)
    datasets["time"] = (t_grid, "time")
    datasets["coords"] = (coords, "state")
    datasets["target"] = (cost.target, "state")
    timing = {
        "optimize": float(nominal.attrs.get("wall_time_s", float("nan"))),
        "identify": float(rom.attrs.get("wall_time_s", float("nan"))),
        "design": float(gains.attrs.get("wall_time_s", float("nan"))),
        "evaluate": float(seconds),
    }
    summary = summary_dict(cfg, stats, rom, timing)
    attrs = {
        "runs": ev.runs, "controllers": json.dumps(list(ev.controllers)),
        "model_steps": int(sum(st.model_steps for st in stats.values())), "wall_time_s": float(seconds),
        "summary_json": json.dumps(summary),
        "band": float("nan") if cost.band is None else cost.band,
        "hold_start": float(t_grid[np.argmax(cost.hold)]) if cost.hold.any() else float("nan"),
        "dt": model.dt,
        "coords_unit": "m" if model.coords is not None else "index",
        "input_names": json.dumps(model.input_names),
        "output_names": json.dumps(model.output_names),
        "model_label": model.label,
        "cost_resolved": json.dumps(cost_settings(cfg, model)),
    }
    path = run_dir / FILENAMES["evaluation"]
    write_artifact(path, "evaluation", datasets, attrs, provenance(cfg, "evaluate", up, ev.seed))
    write_text_atomic(run_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
    if ev.figures:
        from ..report.render import render_report

        render_report(run_dir, progress=progress)

    lines = [f"evaluate: {ev.runs} runs per controller, {seconds:.1f} s -> {path}"]
    for name, m in summary["controllers"].items():
        band = "n/a" if m["in_band_fraction"] is None else f"{m['in_band_fraction']:.1%}"
        lines.append(f"  {name:<12} expected cost {m['expected_cost']:10.4g} (std {m['cost_std']:.3g}), "
                     f"in band {band}, rms error {m['rms_error']:.3g}")
    return StageResult(path, "\n".join(lines), seconds)
