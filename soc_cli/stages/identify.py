"""Stage 2, ``soc identify``: impulse experiments and time-varying ERA -> rom.h5."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..artifacts import write_artifact
from ..config import Config
from ..errors import ConfigError, NumericalError
from ..executors import Executor
from ..numerics.identification.markov import impulse_experiments, performance_experiments
from ..numerics.identification.pod import SKETCH_KEY
from ..numerics.identification.tvera import markov_rel_error, roundoff_floor, tvera, tvera_stacked
from ..numerics.linear import ROM
from ..progress import QUIET, Progress
from .common import StageContext, StageResult, batch_limit, naming, run_stage
from .linear import nominal_from
from .preflight import check_stage
from .problem import Problem

__all__ = ["run", "check", "resolve_max_lag"]

_KEYS = {"rank_tol": "identify.rank_tol", "impulse": "identify.impulse"}


def resolve_max_lag(cfg: Config) -> int | None:
    """The lags the experiments measure: None (every lag) or an integer L (lags 0..L).

    ``auto``: every lag on short horizons (N <= 4 (p + q)), where all of them cost little and
    the ROM is checked against everything; else 2 (p + q): the p + q - 1 lags TV-ERA uses and as
    many again, so ``markov_rel_error`` still checks the ROM past the lags that built it, at a
    cost of n_u N 2 (p + q) experiment steps instead of about n_u N^2 / 2.
    """
    ident = cfg.identify
    window = ident.p + ident.q
    if ident.max_lag == "auto":
        return None if cfg.horizon.steps <= 4 * window else 2 * window
    return ident.max_lag


def check(cfg: Config, problem: Problem) -> None:
    """Refuse settings that cannot work together, before any experiment runs."""
    ident = cfg.identify
    model = problem.model
    N = cfg.horizon.steps
    perf = ident.performance_outputs
    if perf is not None and perf.modes > model.n_x:
        raise ConfigError(
            f"identify.performance_outputs.modes: {perf.modes} POD modes of a field of n_x = {model.n_x} states; "
            f"at most {model.n_x}"
        )
    n_out, rows = (model.n_y, "n_y") if perf is None else (model.n_y + perf.modes, "(n_y + modes)")
    limit = min(ident.p * n_out, ident.q * model.n_u)
    if ident.order != "auto" and ident.order > limit:
        raise ConfigError(
            f"identify.order: {ident.order} is above what the Hankel blocks allow, "
            f"min(p {rows}, q n_u) = min({ident.p}*{n_out}, {ident.q}*{model.n_u}) = {limit}; lower it or raise p, q"
        )
    if ident.q > N:
        raise ConfigError(f"identify.q: must not exceed horizon.steps = {N}, got {ident.q}")
    if isinstance(ident.max_lag, int) and ident.max_lag < ident.p + ident.q - 1:
        raise ConfigError(
            f"identify.max_lag: {ident.max_lag} is below p + q - 1 = {ident.p + ident.q - 1}, the lags the "
            "Hankel matrices of TV-ERA need; raise it, or use auto or null (every lag)"
        )
    batch_limit(ident.batch_size, model.n_x, "identify.batch_size")
    check_stage(cfg, model, "identify")


def _compute(ctx: StageContext) -> StageResult:
    cfg, model = ctx.cfg, ctx.model
    ident = cfg.identify
    N = cfg.horizon.steps
    perf = ident.performance_outputs
    # the states only for the field's round-off scale (performance outputs)
    nominal = nominal_from(ctx.read("nominal"), ctx.problem, states=perf is not None)
    u = nominal.u
    K = N + ident.p - 1
    note = ctx.progress.task("identify", 2)
    n_experiments = model.n_u * N * (2 if ident.difference == "central" else 1)
    note.update(0, f"{n_experiments} impulse experiments")
    max_lag = resolve_max_lag(cfg)
    central = ident.difference == "central"
    rollouts = batch_limit(ident.batch_size, model.n_x, "identify.batch_size")
    if perf is None:
        exp = impulse_experiments(model, model.initial_state(), u, ident.impulse, K, central=central,
                                  max_rollouts=rollouts, max_lag=max_lag, executor=ctx.executor)
    else:
        note.update(0, f"{n_experiments} impulse experiments, twice (POD of the field, then its {perf.modes} modes)")
        pe = performance_experiments(model, model.initial_state(), u, ident.impulse, K, perf.modes,
                                     central=central, max_rollouts=rollouts, max_lag=max_lag,
                                     executor=ctx.executor)
        exp = pe.outputs
    y_scale = float(np.abs(exp.y_nominal).max())
    eps, precision = model.precision, model.precision_dtype.name   # the model's, float32 or float64
    floor = roundoff_floor(y_scale, ident.impulse, ident.p, ident.q, model.n_y, model.n_u, eps=eps)
    note.update(1, "time-varying ERA")
    cap = None if ident.order == "auto" else ident.order
    extra_data: dict = {}
    extra_attrs: dict = {}
    with naming(_KEYS):
        if perf is None:
            rz = tvera(exp.markov, N, ident.p, ident.q, rank_tol=ident.rank_tol, floor=floor, order=cap)
        else:
            x_scale = float(np.abs(nominal.states).max())
            rz, floor, extra_data, extra_attrs = _stacked_rom(cfg, exp, pe, floor, x_scale, cap, max_lag, eps)
    markov = exp.markov[: N + 1]
    err = markov_rel_error(rz.markov(), markov, N, max_lag)
    note.update(2, f"order {int(rz.order.max())}, Markov error {err:.2e}")
    note.close()
    # a model coarser than float64: its Markov parameters carry round-off of about eps max|y| / impulse
    roundoff = None if precision == "float64" else eps * y_scale / ident.impulse / max(float(np.abs(markov).max()), 1e-300)
    advice = "" if roundoff is None else (
        f"; the model returns {precision} (eps {eps:.2g}): its Markov parameters carry round-off of about "
        f"{roundoff:.2g} of their largest (eps max|y| / identify.impulse), a larger identify.impulse lowers it")
    if ident.max_markov_error is not None and not err <= ident.max_markov_error:
        order = int(rz.order.max())
        if cap is None:
            hint = "raise identify.p and identify.q (or the order)"
        elif order >= cap:
            hint = (f"the order is capped at identify.order = {cap}: raise the cap (or set auto), "
                    "or identify.p and identify.q")
        else:
            hint = f"raise identify.p and identify.q (the order cap identify.order = {cap} is not reached)"
        raise NumericalError(
            f"identify: the order-{order} ROM misses the experiments' Markov parameters by "
            f"{err:.3g} (relative; identify.max_markov_error = {ident.max_markov_error:g}); the Hankel "
            f"window p = {ident.p}, q = {ident.q} steps is likely shorter than the system's memory: "
            f"{hint}{advice}"
        )
    seconds = ctx.seconds()
    datasets = {
        "markov": (markov, "time,time,output,input"),
        "A": (rz.A, "time,rom,rom"),
        "B": (rz.B, "time,rom,input"),
        "C": (rz.C, "time,output,rom"),
        "order": (rz.order.astype(np.int64), "time"),
        "singular_values": (rz.singular_values, "time,index"),
        "y_nominal": (exp.y_nominal, "time,output"),
        **extra_data,
    }
    attrs = {
        "p": ident.p, "q": ident.q, "impulse": ident.impulse, "difference": ident.difference,
        "order_setting": str(ident.order), "rank_tol": ident.rank_tol, "roundoff_floor": floor,
        "markov_rel_error": err, "model_steps": int(exp.model_steps), "wall_time_s": float(seconds),
        "model_time_s": ctx.model_seconds(),
        "experiment_horizon": K, "model_precision": precision, "model_eps": eps,
        # the largest lag measured (every lag: K - 1); markov[k, j] is zero beyond it
        "max_lag": int(K - 1 if max_lag is None else max_lag), "max_lag_setting": str(ident.max_lag),
        **extra_attrs,
    }
    path = write_artifact(ctx.path, "rom", datasets, attrs, ctx.provenance(None))
    how = f"auto, rank_tol {ident.rank_tol:g}" if ident.order == "auto" else f"cap {ident.order}"
    lags = "every lag" if max_lag is None else f"lags <= {max_lag}"
    if perf is not None:
        how += (f"; outputs [y; z], z = {extra_attrs['pod_modes']} POD modes, "
                f"z Markov error {extra_attrs['markov_z_rel_error']:.2e}")
    summary = (
        f"identify: {n_experiments} impulse experiments ({lags}, {exp.model_steps:,} model steps), "
        f"ROM order {int(rz.order.max())} ({how}), Markov error {err:.2e}, {seconds:.1f} s -> {path}"
    )
    if roundoff is not None:
        summary += f"\n  round-off floor scaled to the model's precision{advice}"
    return StageResult(path, summary, seconds)


def _stacked_rom(cfg: Config, exp, pe, floor_y: float, x_scale: float, cap: int | None, max_lag: int | None,
                 eps: float):
    """TV-ERA on the outputs ``[y; z]`` (``identify.performance_outputs``): the ROM (its sensor rows
    ``C``, its performance outputs ``C_z`` and their POD basis), the stacked floor, and rom.h5's
    extra datasets and attributes.

    Each block is scaled by its Frobenius norm (:func:`~..numerics.identification.tvera.tvera_stacked`), so
    the n_y sensors and the r_z field modes weigh alike in the Hankel SVD. The z block's round-off
    floor is :func:`roundoff_floor` with ``max |x_nominal|`` for ``max |y|``: a coefficient
    ``u' dx`` of a unit vector ``u`` carries about the round-off of one state's difference.
    """
    ident = cfg.identify
    N, n_y = cfg.horizon.steps, exp.y_nominal.shape[1]
    pod = pe.pod
    r_z = pod.U.shape[1]
    if r_z == 0:
        raise NumericalError("identify: the impulse experiments move no state (POD of an all-zero field); "
                             "check the impulse size, or drop identify.performance_outputs")
    floor_z = roundoff_floor(x_scale, ident.impulse, ident.p, ident.q, r_z, exp.markov.shape[3], eps=eps)
    rz, scales = tvera_stacked([exp.markov, pe.markov_z], N, ident.p, ident.q, rank_tol=ident.rank_tol,
                               floors=[floor_y, floor_z], order=cap)
    rom = ROM(A=rz.A, B=rz.B, C=rz.C[:, :n_y], order=rz.order, singular_values=rz.singular_values,
              C_z=rz.C[:, n_y:], pod_basis=pod.U)
    err_z = markov_rel_error(rom.markov(performance=True), pe.markov_z[: N + 1], N, max_lag)
    floor = float(np.sqrt((floor_y / scales[0]) ** 2 + (floor_z / scales[1]) ** 2))
    data = {
        "C_z": (np.ascontiguousarray(rom.C_z), "time,performance,rom"),
        "pod_basis": (pod.U, "state,performance"),
        "pod_singular_values": (pod.s, "performance"),
    }
    attrs = {
        "performance_outputs": ident.performance_outputs.kind, "pod_modes": int(r_z),
        "pod_modes_setting": int(ident.performance_outputs.modes),
        "pod_energy_captured": pod.captured, "pod_energy_outside_sketch": pod.outside,
        "pod_sketch_columns": int(pod.V.shape[0]), "pod_sketch_key": SKETCH_KEY,
        "output_scale_y": float(scales[0]), "output_scale_z": float(scales[1]),
        "roundoff_floor_y": floor_y, "roundoff_floor_z": floor_z,
        "markov_z_rel_error": err_z,
    }
    return rom, floor, data, attrs


def run(cfg: Config, run_dir: str | Path, progress: Progress = QUIET, force: bool = False,
        problem: Problem | None = None, executor: Executor | None = None) -> StageResult:
    """Run the identify stage: reads ``nominal.h5``, writes ``rom.h5``."""
    return run_stage("identify", cfg, run_dir, progress, force, check, _compute, problem, executor)

