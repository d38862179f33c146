"""Stage 2, ``soc identify``: impulse experiments and time-varying ERA -> rom.h5."""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path

import numpy as np

from ..artifacts import file_sha256, read_h5_arrays
from ..config import Config
from ..errors import ArtifactError, ConfigError, NumericalError
from ..executors import Executor
from ..numerics.identification.markov import (MarkovExperiments, WithPerformance, direct_term, impulse_experiments,
                                              initial_experiments,
                                              performance_experiments)
from ..numerics.identification.pod import SKETCH_KEY
from ..numerics.identification.lsq import (BLOCK, ExperimentDesign, Moments, markov_lsq, parameters_per_time,
                                           random_experiments)
from ..numerics.identification.tvera import markov_rel_error, noise_floor, roundoff_floor, tvera, tvera_stacked
from ..numerics.linear import ROM, rom_markov
from ..progress import QUIET, Progress
from .chance import round_attrs
from .common import StageContext, StageOutput, StageResult, batch_limit, naming, run_stage
from .linear import nominal_from
from .preflight import check_stage
from .problem import Problem, noise_settings

__all__ = ["run", "check", "resolve_max_lag", "windows", "read_data"]

_KEYS = {"rank_tol": "identify.rank_tol", "impulse": "identify.impulse"}


def resolve_max_lag(cfg: Config) -> int | None:
    """The lags the experiments measure: None (every lag) or an integer L (lags 0..L).

    ``auto``: every lag on short horizons (N <= 4 (p + q)), where all of them cost little and
    the ROM is checked against everything; else 2 (p + q): the p + q - 1 lags TV-ERA uses and as
    many again, so ``markov_rel_error`` still checks the ROM past the lags that built it, at a
    cost of n_u N 2 (p + q) experiment steps instead of about n_u N^2 / 2.
    """
    ident = cfg.identify
    window = max(p + q for p, q in windows(cfg))
    if ident.max_lag == "auto":
        return None if cfg.horizon.steps <= 4 * window else 2 * window
    return ident.max_lag


def windows(cfg: Config) -> list[tuple[int, int]]:
    """The Hankel windows ``(p, q)`` identify may use, smallest first: ``[(p, q)]`` as set, or
    with ``p`` and/or ``q`` auto the windows 5, 10, 15, ... up to ``identify.max_window`` (``q``
    at most ``horizon.steps``)."""
    ident = cfg.identify
    if ident.p != "auto" and ident.q != "auto":
        return [(ident.p, ident.q)]
    N = cfg.horizon.steps
    sizes = list(range(5, ident.max_window + 1, 5)) or [ident.max_window]
    if sizes[-1] != ident.max_window:
        sizes.append(ident.max_window)
    out = []
    for w in sizes:
        pq = (w if ident.p == "auto" else ident.p, min(N, w) if ident.q == "auto" else ident.q)
        if pq not in out:
            out.append(pq)
    return out


def check(cfg: Config, problem: Problem) -> None:
    """Refuse settings that cannot work together, before any experiment runs."""
    ident = cfg.identify
    model = problem.model
    N = cfg.horizon.steps
    perf = ident.performance_outputs
    if problem.cost.performance is not None and (ident.experiments == "random" or "auto" in (ident.p, ident.q)):
        raise ConfigError(
            "cost.performance_weight: the task's performance outputs are identified by impulse experiments with a "
            "set Hankel window only (identify.experiments: impulse, integer p and q)")
    if perf is not None and problem.cost.performance is not None:
        raise ConfigError(
            "identify.performance_outputs: POD outputs and the task's performance outputs (cost.performance_*) "
            "cannot be identified together yet; drop one (the model's own z carries the task to the ROM)"
        )
    if perf is not None and perf.modes > model.n_x:
        raise ConfigError(
            f"identify.performance_outputs.modes: {perf.modes} POD modes of a field of n_x = {model.n_x} states; "
            f"at most {model.n_x}"
        )
    n_out, rows = (model.n_y, "n_y") if perf is None else (model.n_y + perf.modes, "(n_y + modes)")
    p, q = windows(cfg)[-1]
    n_in, cols = (model.n_u, "n_u") if model.n_w is None else (model.n_u + model.n_w, "(n_u + n_w)")
    limit = min(p * n_out, q * n_in)
    if ident.order != "auto" and ident.order > limit:
        raise ConfigError(
            f"identify.order: {ident.order} is above what the Hankel blocks allow, "
            f"min(p {rows}, q {cols}) = min({p}*{n_out}, {q}*{n_in}) = {limit}; lower it or raise p, q"
        )
    if ident.q != "auto" and ident.q > N:
        raise ConfigError(f"identify.q: must not exceed horizon.steps = {N}, got {ident.q}")
    if isinstance(ident.max_lag, int) and ident.max_lag < p + q - 1:
        what = "p + q - 1" if len(windows(cfg)) == 1 else "p + q - 1 of the largest window (identify.max_window)"
        raise ConfigError(
            f"identify.max_lag: {ident.max_lag} is below {what} = {p + q - 1}, the lags the "
            "Hankel matrices of TV-ERA need; raise it, or use auto or null (every lag)"
        )
    random = ident.experiments == "random"
    if not random:
        for key in ("experiment_noise", "markov_tolerance", "max_model_steps"):
            if getattr(ident, key) not in (False, None):
                raise ConfigError(f"identify.{key}: applies to identify.experiments: random only (impulse "
                                  "differences of noisy rollouts carry no error estimate); set experiments: random")
        if ident.experiment_count != "auto":
            raise ConfigError("identify.experiment_count: applies to identify.experiments: random only; "
                              "set experiments: random (the impulse experiments are one per channel and time)")
        if model.stochastic:
            raise ConfigError(f"identify.experiments: impulse needs a noise-free model, and model {model.label} "
                              "declares stochastic = True; set identify.experiments: random")
    else:
        if model.n_w is not None:
            raise ConfigError(f"identify.experiments: random does not yet measure disturbance channels, and model "
                              f"{model.label} declares n_w = {model.n_w}; use identify.experiments: impulse")
        if perf is not None:
            raise ConfigError("identify.performance_outputs: needs identify.experiments: impulse (the POD of the "
                              "field is taken from the impulse experiments' snapshots); set it to null")
        if ident.difference != "forward":
            raise ConfigError("identify.difference: applies to identify.experiments: impulse only; drop it")
        L = resolve_max_lag(cfg)
        L = N + p - 2 if L is None else L
        need = parameters_per_time(L, model.n_u) + 2
        if ident.experiment_count != "auto" and ident.experiment_count < need:
            raise ConfigError(
                f"identify.experiment_count: {ident.experiment_count} experiments for {need - 2} unknowns per output "
                f"time (lags 0..{L} of {model.n_u} inputs, and the intercept); at least {need}, or lower "
                "identify.max_lag")
    batch_limit(ident.batch_size, model.n_x, "identify.batch_size")
    check_stage(cfg, model, "identify")


def _impulse_steps(N: int, K: int, n_u: int, max_lag: int | None, n_signs: int = 1) -> int:
    """Model steps of the impulse experiments (their chunks' nominals aside)."""
    j = np.arange(N)
    last = np.minimum(j + 1 + (K if max_lag is None else max_lag), K)
    return int(n_u * n_signs * np.sum(last - j) + K)


def _compute(ctx: StageContext, data: Path | None = None) -> StageOutput:
    cfg, model = ctx.cfg, ctx.model
    ident = cfg.identify
    N = cfg.horizon.steps
    perf = ident.performance_outputs
    task_z = ctx.problem.cost.performance is not None     # the model's own performance outputs
    # the states only for the field's round-off scale (performance outputs) or the direct term
    nominal = nominal_from(ctx.read("nominal"), ctx.problem, states=perf is not None or task_z)
    u = nominal.u
    wins = windows(cfg)
    K = N + max(p for p, _ in wins) - 1
    max_lag = resolve_max_lag(cfg)
    if data is not None and model.n_w is not None:
        raise ConfigError(f"soc identify --data: recorded data carry no disturbance channels, and model "
                          f"{model.label} declares n_w = {model.n_w}; identify it by impulse experiments")
    records = None if data is None else read_data(data, N, model.n_u, model.n_y, max_lag)   # before any output
    note = ctx.progress.task("identify", 2)
    n_w = model.n_w or 0     # the disturbance's channels: n_w more experiments per impulse time
    n_u = model.n_u
    n_experiments = (n_u + n_w) * N * (2 if ident.difference == "central" else 1)
    central = ident.difference == "central"
    rollouts = batch_limit(ident.batch_size, model.n_x, "identify.batch_size")
    noisy: dict | None = None      # random experiments or recorded data: their least squares
    pe = None
    if data is not None:
        note.update(0, f"least squares on the records of {data.name}")
        exp, noisy = _from_data(ctx, data, records, K, max_lag)
    elif ident.experiments == "random":
        exp, noisy = _random(ctx, u, K, max_lag, rollouts, note)
    elif perf is None:
        note.update(0, f"{n_experiments} impulse experiments")
        source = WithPerformance(model) if task_z else model
        exp = impulse_experiments(source, model.initial_state(), u, ident.impulse, K, central=central,
                                  max_rollouts=rollouts, max_lag=max_lag, executor=ctx.executor)
        if task_z:
            note.update(0, f"{n_experiments} impulse experiments of [y; z], z the model's {model.n_z} "
                           "performance outputs")
            exp, exp_z = _split_outputs(exp, model.n_y)
    else:
        note.update(0, f"{n_experiments} impulse experiments, twice (POD of the field, then its {perf.modes} modes)")
        pe = performance_experiments(model, model.initial_state(), u, ident.impulse, K, perf.modes,
                                     central=central, max_rollouts=rollouts, max_lag=max_lag,
                                     executor=ctx.executor)
        exp = pe.outputs
    # the initial spread's image T (initial_cov: model): r_0 more experiments from x0 + impulse F,
    # realized as columns of every Hankel matrix that are always past (tvera's ``initial``)
    # (the model's initial_spread() whatever its rank, or a config's low-rank matrix, r_0 < n_x: a full
    # n_x x n_x initial_cov in the config keeps design.initial_cov, as a scalar or a list does; random
    # experiments and recorded data carry no such experiments)
    F = ctx.problem.initial_factor if noisy is None else None
    from_model = isinstance(noise_settings(cfg, model)[0]["initial_cov"], str)   # initial_cov: model
    F = F if F is not None and (F.shape[1] < model.n_x or from_model) else None
    g_0, g_z, g_scale = None, None, 1.0
    if F is not None:
        note.update(0, f"{F.shape[1]} experiments from the initial spread's directions")
        g_0, g_z, g_steps = initial_experiments(model, model.initial_state(), u, F, ident.impulse, K,
                                                basis=None if pe is None else pe.pod.U, performance=task_z)
        exp = MarkovExperiments(exp.markov, exp.y_nominal, exp.model_steps + g_steps)
        g_scale = _initial_scale(exp.markov, g_0, N, max(p for p, _ in wins), n_u)
    y_scale = float(np.abs(exp.y_nominal).max())
    impulse = ident.impulse if noisy is None else noisy["impulse"]
    if data is not None:
        eps, precision = float(np.finfo(float).eps), "float64"     # the records' own, not a model's
    else:
        eps, precision = model.precision, model.precision_dtype.name   # the model's, float32 or float64
    note.update(1, "time-varying ERA")
    cap = None if ident.order == "auto" else ident.order
    # [B | B_w] are realized jointly: the disturbance's Markov parameters are extra input columns
    # of the same Hankel matrices (so A, C are shared), scaled to the inputs' Frobenius norm
    w_scale = _disturbance_scale(exp.markov, N, max(p for p, _ in wins), n_u) if n_w else 1.0
    markov = np.ascontiguousarray(exp.markov[: N + 1, :, :, :n_u]) if n_w else exp.markov[: N + 1]

    def realize(p: int, q: int):
        rom, C, floor, extra_data, extra_attrs = _realize(p, q)
        if n_w and rom.B_w is None:   # the disturbance's columns apart, back to their own scale
            rom = ROM(A=rom.A, B=np.ascontiguousarray(rom.B[:, :, :n_u]), C=rom.C, order=rom.order,
                      singular_values=rom.singular_values, C_z=rom.C_z, pod_basis=rom.pod_basis,
                      B_w=np.ascontiguousarray(rom.B[:, :, n_u:] / w_scale), initial_factor=rom.initial_factor)
        return rom, C, floor, extra_data, extra_attrs

    def _realize(p: int, q: int):
        floor = roundoff_floor(y_scale, impulse, p, q, model.n_y, n_u + n_w, eps=eps) * max(1.0, w_scale)
        with naming(_KEYS):
            if task_z:   # the model's own performance outputs, the task stated on them
                stacking = _Stacking(x_scale=1.0, cap=cap, max_lag=max_lag, eps=eps, n_u=n_u, w_scale=w_scale,
                                     initial=None if g_0 is None else (g_0 * g_scale, g_z * g_scale))
                rom, floor, extra_data, extra_attrs = _task_rom(cfg, model, nominal, (exp, exp_z), floor, stacking)
                if g_0 is not None:   # T back to xi's own scale
                    rom = dataclasses.replace(rom, initial_factor=rom.initial_factor / g_scale)
                return rom, rom.C, floor, extra_data, extra_attrs
            if perf is None:
                if noisy is not None:   # the noise floor where it lies above round-off
                    floor = np.maximum(floor, noise_floor(noisy["std"], N, p, q))
                try:
                    rz = tvera(_scaled(exp.markov, n_u, w_scale), N, p, q, rank_tol=ident.rank_tol, floor=floor,
                           order=cap, initial=None if g_0 is None else g_0 * g_scale)
                except NumericalError as err:
                    if noisy is None or "order 0 at all k" not in str(err):
                        raise
                    raise NumericalError(
                        f"identify: every Hankel matrix is below the experiments' noise floor (order 0 at all k; "
                        f"Markov relative standard error {noisy['rel_std']:.3g}): the noise hides the response; "
                        "use more experiments (identify.experiment_count or markov_tolerance), a larger "
                        "identify.impulse, or records with less noise") from None
                if g_0 is not None:   # T back to xi's own scale
                    rz = dataclasses.replace(rz, initial_factor=rz.initial_factor / g_scale)
                return rz, rz.C, floor, {}, {}
            stacking = _Stacking(x_scale=float(np.abs(nominal.states).max()), cap=cap, max_lag=max_lag, eps=eps,
                                 n_u=n_u, w_scale=w_scale,
                                 initial=None if g_0 is None else (g_0 * g_scale, g_z * g_scale))
            rom, floor, extra_data, extra_attrs = _stacked_rom(cfg, exp, pe, floor, p, q, stacking)
            if g_0 is not None:   # T back to xi's own scale
                rom = dataclasses.replace(rom, initial_factor=rom.initial_factor / g_scale)
            return rom, rom.C, floor, extra_data, extra_attrs

    window_attrs: dict = {}
    if len(wins) == 1:
        p, q = wins[0]
        rz, C, floor, extra_data, extra_attrs = realize(p, q)
    else:
        (p, q), (rz, C, floor, extra_data, extra_attrs), window_attrs = _auto_window(
            cfg, wins, realize, markov, None if pe is None else pe.markov_z[: N + 1], noisy, max_lag, note)
    if n_w:
        markov_w = np.ascontiguousarray(exp.markov[: N + 1, :, :, n_u:])
        err_w = markov_rel_error(rom_markov(rz.A, rz.B_w, rz.C), markov_w, N, max_lag)
        extra_data["B_w"] = (rz.B_w, "time,rom,disturbance")
        extra_data["markov_w"] = (markov_w, "time,time,output,disturbance")
        extra_attrs.update({"n_w": int(n_w), "markov_w_rel_error": err_w, "disturbance_scale": float(w_scale)})
    if rz.initial_factor is not None:
        g_rom = np.einsum("kyr,kri->kyi", rz.C, _propagated(rz.A, rz.initial_factor))
        err_0 = float(np.linalg.norm(g_rom - g_0[: N + 1]) / max(np.linalg.norm(g_0[: N + 1]), 1e-300))
        extra_data["initial_factor"] = (rz.initial_factor, "rom,spread")
        extra_data["initial_response"] = (np.ascontiguousarray(g_0[: N + 1]), "time,output,spread")
        extra_attrs.update({"initial_spread_rank": int(F.shape[1]), "initial_rel_error": err_0,
                            "initial_scale": float(g_scale)})
    err = markov_rel_error(rz.markov(), markov, N, max_lag)
    note.update(2, f"order {int(rz.order.max())}, Markov error {err:.2e}")
    note.close()
    # a model coarser than float64: its Markov parameters carry round-off of about eps max|y| / impulse
    roundoff = None if precision == "float64" else eps * y_scale / ident.impulse / max(float(np.abs(markov).max()), 1e-300)
    advice = "" if roundoff is None else (
        f"; the model returns {precision} (eps {eps:.2g}): its Markov parameters carry round-off of about "
        f"{roundoff:.2g} of their largest (eps max|y| / identify.impulse), a larger identify.impulse lowers it")
    # noisy experiments: a ROM that misses them by their own noise is as good as they allow
    noise_rel = None if noisy is None else noisy["rel_std"]
    limit = ident.max_markov_error
    if limit is not None and noise_rel is not None:
        limit = max(limit, 2.0 * noise_rel)
    if limit is not None and not err <= limit:
        order = int(rz.order.max())
        if cap is None:
            hint = "raise identify.p and identify.q (or the order)"
        elif order >= cap:
            hint = (f"the order is capped at identify.order = {cap}: raise the cap (or set auto), "
                    "or identify.p and identify.q")
        else:
            hint = f"raise identify.p and identify.q (the order cap identify.order = {cap} is not reached)"
        noise_text = "" if noise_rel is None else (
            f", twice the experiments' relative standard error {noise_rel:.3g} being below it")
        raise NumericalError(
            f"identify: the order-{order} ROM misses the experiments' Markov parameters by "
            f"{err:.3g} (relative; identify.max_markov_error = {ident.max_markov_error:g}{noise_text}); the Hankel "
            f"window p = {p}, q = {q} steps is likely shorter than the system's memory: "
            f"{hint}{advice}"
        )
    seconds = ctx.seconds()
    datasets = {
        "markov": (markov, "time,time,output,input"),
        "A": (rz.A, "time,rom,rom"),
        "B": (rz.B, "time,rom,input"),
        "C": (C, "time,output,rom"),
        "order": (rz.order.astype(np.int64), "time"),
        "singular_values": (rz.singular_values, "time,index"),
        "y_nominal": (exp.y_nominal, "time,output"),
        **extra_data,
    }
    floor_attr = float(np.max(floor))
    attrs = {
        "p": p, "q": q, "impulse": ident.impulse, "difference": ident.difference,
        "order_setting": str(ident.order), "rank_tol": ident.rank_tol, "roundoff_floor": floor_attr,
        "markov_rel_error": err, "model_steps": int(exp.model_steps), "wall_time_s": float(seconds),
        "model_time_s": ctx.model_seconds(),
        "experiment_horizon": K, "model_precision": precision, "model_eps": eps,
        # the largest lag measured (every lag: K - 1); markov[k, j] is zero beyond it
        "max_lag": int(K - 1 if max_lag is None else max_lag), "max_lag_setting": str(ident.max_lag),
        **extra_attrs, **window_attrs,
        **round_attrs(ctx.problem, "identify"),
    }
    if noisy is not None:
        datasets["markov_std"] = (noisy["std"][: N + 1], "time,time,output,input")
        attrs["roundoff_floor"] = float(roundoff_floor(y_scale, impulse, p, q, model.n_y, model.n_u, eps=eps))
        attrs.update(noisy["attrs"])
        attrs["noise_floor"] = floor_attr
        attrs["noise_floor_median"] = float(np.median(floor))
        attrs["order_supported"] = int(rz.order.max())
    how = f"auto, rank_tol {ident.rank_tol:g}" if ident.order == "auto" else f"cap {ident.order}"
    lags = "every lag" if max_lag is None else f"lags <= {max_lag}"
    if perf is not None:
        how += (f"; outputs [y; z], z = {extra_attrs['pod_modes']} POD modes, "
                f"z Markov error {extra_attrs['markov_z_rel_error']:.2e}")
    elif task_z:
        how += (f"; outputs [y; z], z = the model's {model.n_z} performance outputs, "
                f"z Markov error {extra_attrs['markov_z_rel_error']:.2e}")
    if n_w:
        how += f"; B_w of {n_w} disturbance channels, their Markov error {extra_attrs['markov_w_rel_error']:.2e}"
    if window_attrs:
        how += f"; window {window_attrs['window_reason']}"
    if noisy is None:
        what = f"{n_experiments} impulse experiments ({lags}, {exp.model_steps:,} model steps)"
        order_text = f"ROM order {int(rz.order.max())}"
    else:
        what = noisy["what"] + f" ({lags}, {exp.model_steps:,} model steps), Markov relative standard error " \
            f"{noise_rel:.2e}, noise floor {floor_attr:.3g} (largest over k)"
        order_text = f"ROM order {int(rz.order.max())} supported"
    summary = (
        f"identify: {what}, {order_text} ({how}), Markov error {err:.2e}, {seconds:.1f} s -> {ctx.path}"
    )
    if roundoff is not None:
        summary += f"\n  round-off floor scaled to the model's precision{advice}"
    return StageOutput(datasets, attrs, summary)


def _lag_mask(N: int, lo: int, hi: int) -> np.ndarray:
    """``(N+1, N)`` mask of the entries ``(k, j)`` with lag ``k - j - 1`` in ``[lo, hi]``."""
    lag = np.arange(N + 1)[:, None] - np.arange(N)[None, :] - 1
    return (lag >= lo) & (lag <= hi)


def _held_out(rom: np.ndarray, exp: np.ndarray, mask: np.ndarray) -> float:
    den = float(np.linalg.norm(exp[mask]))
    num = float(np.linalg.norm((rom - exp)[mask]))
    return 0.0 if num == 0 else (num / den if den > 0 else float("inf"))


def _auto_window(cfg: Config, wins: list[tuple[int, int]], realize, markov: np.ndarray, markov_z, noisy,
                 max_lag: int | None, note):
    """``p``, ``q`` auto: the smallest window whose ROM reproduces the measured Markov parameters
    on the lags it was not fitted on.

    TV-ERA with ``(p, q)`` reads lags ``0 .. p + q - 1`` (the shifted Hankel matrix the last);
    lags ``p + q .. 2 (p + q)`` (as far as measured) are held out. A window is accepted when the
    ROM's relative error there is at most :data:`WINDOW_TOL` or, for noisy experiments, three
    times the held-out entries' own relative standard error (what a ROM with the true Markov
    parameters would miss them by), whichever is larger. If none is, the window with the
    smallest held-out error is kept and the reason says so. Returns ``(p, q)``, ``realize``'s
    result and rom.h5's attributes ``p_setting``, ``q_setting``, ``window_held_out_error``,
    ``window_target`` and ``window_reason``.
    """
    ident = cfg.identify
    N = cfg.horizon.steps
    top = N - 1 if max_lag is None else max_lag
    tried: list[str] = []
    best = None
    for p, q in wins:
        note.update(1, f"time-varying ERA, window p = {p}, q = {q}")
        try:
            result = realize(p, q)
        except NumericalError:
            tried.append(f"{p}/{q}: no ROM")
            continue
        rz, C = result[0], result[1]
        mask = _lag_mask(N, p + q, min(2 * (p + q), top))
        if not mask.any():          # nothing left to check on: the horizon is shorter than the window
            mask = _lag_mask(N, 0, top)
        err = _held_out(rom_markov(rz.A, rz.B, C), markov, mask)
        if markov_z is not None and len(result) > 2:
            C_z = result[3].get("C_z")
            if C_z is not None:
                err = max(err, _held_out(rom_markov(rz.A, rz.B, C_z[0]), markov_z, mask))
        target = WINDOW_TOL
        if noisy is not None:
            std = noisy["std"][: N + 1]
            den = float(np.linalg.norm(markov[mask]))
            if den > 0:
                target = max(target, 3.0 * float(np.linalg.norm(std[mask])) / den)
        tried.append(f"{p}/{q}: {err:.2g}")
        if best is None or err < best[0]:
            best = (err, target, (p, q), result)
        if err <= target:
            reason = (f"p = {p}, q = {q}: the first of {', '.join(f'{a}/{b}' for a, b in wins)} whose ROM reproduces "
                      f"the held-out lags {p + q}..{min(2 * (p + q), top)} to {err:.2g} (target {target:.2g})")
            return (p, q), result, _window_attrs(ident, err, target, reason)
    if best is None:
        raise NumericalError(f"identify: p, q auto: no window of {', '.join(f'{a}/{b}' for a, b in wins)} gives a ROM "
                             "(every Hankel matrix below the floor); check the experiments")
    err, target, (p, q), result = best
    reason = (f"p = {p}, q = {q}: no window up to identify.max_window = {ident.max_window} reproduces the held-out "
              f"lags to {target:.2g}; the best held-out error {err:.2g} (p/q: error: {'; '.join(tried)})")
    return (p, q), result, _window_attrs(ident, err, target, reason)


def _window_attrs(ident, err: float, target: float, reason: str) -> dict:
    return {"p_setting": str(ident.p), "q_setting": str(ident.q), "window_held_out_error": float(err),
            "window_target": float(target), "window_reason": reason}


# p, q auto: the held-out lags' relative error a noise-free window must reach (the ROM's own
# truncation at rank_tol leaves about 1e-7 of it on the paper's slab whatever the window).
WINDOW_TOL = 1.0e-4


def _target_count(ident, pilot_rel: float, pilot: int, budget_M: int) -> int:
    """M for ``identify.markov_tolerance``: the pilot's relative standard error times
    ``sqrt(pilot / M)`` (the 1/sqrt(M) law) at the tolerance, within the budget."""
    want = math.ceil(pilot * (pilot_rel / ident.markov_tolerance) ** 2)
    return int(min(max(want, pilot), budget_M))


def _noisy_facts(fit, M: int, impulse: float, what: str, attrs: dict) -> dict:
    markov, std = fit.markov, fit.markov_std
    est = std > 0
    # ||h||_F^2 estimated without the noise's own share (E ||h_est||^2 = ||h||^2 + ||std||^2)
    noise2 = float(np.sum(std[est] ** 2))
    signal2 = float(np.sum(markov[est] ** 2)) - noise2
    rel = float(np.sqrt(noise2 / signal2)) if signal2 > 0 else float("inf")
    return {"std": std, "rel_std": rel, "impulse": impulse, "what": what,
            "attrs": {**attrs, "experiment_count": int(M), "markov_rel_std": rel,
                      "lsq_dof": int(fit.dof)}}


class _Experiments:
    """What the ROM is built from (the impulse experiments' :class:`MarkovExperiments` shape)."""

    def __init__(self, markov: np.ndarray, y_nominal: np.ndarray, model_steps: int) -> None:
        self.markov, self.y_nominal, self.model_steps = markov, y_nominal, model_steps


def _random(ctx: StageContext, u: np.ndarray, K: int, max_lag: int | None, rollouts: int, note):
    """``identify.experiments: random``: M random-input experiments and their least squares."""
    cfg, model, problem = ctx.cfg, ctx.model, ctx.problem
    ident = cfg.identify
    N = cfg.horizon.steps
    L = K - 1 if max_lag is None else max_lag
    need = parameters_per_time(L, model.n_u) + 2
    impulse_steps = _impulse_steps(N, K, model.n_u, max_lag)
    budget = ident.max_model_steps if ident.max_model_steps is not None else 100 * impulse_steps
    budget_M = max(need, budget // K)
    W_sqrt = problem.W_sqrt if ident.experiment_noise else None
    V_sqrt = problem.V_sqrt if ident.experiment_noise else None
    design = ExperimentDesign(ident.impulse, K, L, seed=ident.experiment_seed, W_sqrt=W_sqrt, V_sqrt=V_sqrt,
                              max_rollouts=rollouts)
    run = functools.partial(random_experiments, model, model.initial_state(), u, design, executor=ctx.executor)
    attrs: dict = {"experiments": "random", "experiment_seed": int(ident.experiment_seed),
                   "experiment_noise": bool(ident.experiment_noise), "lsq_max_lag": int(L),
                   "markov_tolerance": "none" if ident.markov_tolerance is None else float(ident.markov_tolerance),
                   "max_model_steps": int(budget)}
    steps = 0
    if ident.experiment_count != "auto":
        M = int(ident.experiment_count)
        note.update(0, f"{M} random-input experiments")
        moments, y_nom, steps = run(M)
    elif ident.markov_tolerance is None:
        M = max(2 * need, -(-impulse_steps // K))
        note.update(0, f"{M} random-input experiments (the impulse experiments' model steps)")
        moments, y_nom, steps = run(M)
    else:
        pilot = min(BLOCK * -(-2 * need // BLOCK), max(need, (budget_M // BLOCK) * BLOCK))
        note.update(0, f"a pilot of {pilot} random-input experiments")
        moments, y_nom, steps = run(pilot)
        fit = markov_lsq(moments)
        rel = _noisy_facts(fit, pilot, ident.impulse, "", {})["rel_std"]
        attrs["pilot_count"], attrs["pilot_rel_std"] = int(pilot), float(rel)
        M = pilot
        for _ in range(3):      # the 1/sqrt(M) law from the estimate so far; once more if it fell short
            want = _target_count(ident, rel, M, budget_M) if np.isfinite(rel) else budget_M
            if want <= M or rel <= ident.markov_tolerance:
                break
            want = max(want, M + BLOCK) if want < budget_M else want
            want = -(-want // BLOCK) * BLOCK if want < budget_M else want
            note.update(0, f"{want} random-input experiments (relative standard error {rel:.2g} after {M})")
            moments, _, more = run(want, moments=moments, start=M)
            steps += more
            M = want
            fit = markov_lsq(moments)
            rel = _noisy_facts(fit, M, ident.impulse, "", {})["rel_std"]
    fit = markov_lsq(moments)
    noise = ", with the config's process and measurement noise" if ident.experiment_noise else ""
    own = ", the model's own noise" if model.stochastic else ""
    what = f"{M} random-input experiments (+-{ident.impulse:g} binary{noise}{own})"
    if ident.markov_tolerance is not None:
        facts = _noisy_facts(fit, M, ident.impulse, what, attrs)
        met = facts["rel_std"] <= ident.markov_tolerance
        facts["what"] += (f", markov_tolerance {ident.markov_tolerance:g} "
                          f"{'met' if met else 'not met within the budget of ' + format(budget, ',') + ' model steps'}")
        facts["attrs"]["markov_tolerance_met"] = bool(met)
    else:
        facts = _noisy_facts(fit, M, ident.impulse, what, attrs)
    return _Experiments(fit.markov, y_nom, int(steps)), facts


def read_data(path: Path, N: int, n_u: int, n_y: int, max_lag: int | None) -> tuple[np.ndarray, np.ndarray]:
    """The records of ``soc identify --data FILE``: ``du (M, T, n_u)`` and ``dy (M, T+1, n_y)``
    with ``T >= N``, from an NPZ or HDF5 file (datasets ``du``, ``dy``), enough of them for the
    lags ``0 .. max_lag`` (None: every lag); ArtifactError naming what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise ArtifactError(f"{path}: no such data file (expected NPZ or HDF5 with datasets du and dy)")
    try:
        if path.suffix.lower() == ".npz":
            with np.load(path, allow_pickle=False) as fh:
                arrays = {k: np.asarray(fh[k]) for k in ("du", "dy") if k in fh.files}
        else:
            arrays = read_h5_arrays(path, ("du", "dy"))
    except Exception as err:   # not a readable NPZ/HDF5 file
        raise ArtifactError(f"{path}: not a readable NPZ or HDF5 file ({type(err).__name__}: {err})") from None
    missing = [k for k in ("du", "dy") if k not in arrays]
    if missing:
        raise ArtifactError(f"{path}: dataset {' and '.join(missing)} missing; expected du (M, T, n_u) and "
                            "dy (M, T+1, n_y), deviations from nominal.h5's u and y")
    du, dy = arrays["du"], arrays["dy"]
    for name, a in (("du", du), ("dy", dy)):
        if a.dtype.kind not in "fiu":
            raise ArtifactError(f"{path}: dataset {name} has dtype {a.dtype}, expected numbers")
    if du.ndim != 3 or du.shape[2] != n_u or du.shape[1] < N:
        raise ArtifactError(f"{path}: du has shape {du.shape}, expected (M, T, n_u = {n_u}) with T >= "
                            f"horizon.steps = {N}")
    M, T = du.shape[:2]
    if dy.shape != (M, T + 1, n_y):
        raise ArtifactError(f"{path}: dy has shape {dy.shape}, expected (M, T+1, n_y) = ({M}, {T + 1}, {n_y}) "
                            "to match du (outputs at times 0..T)")
    du, dy = du.astype(float), dy.astype(float)
    if not (np.isfinite(du).all() and np.isfinite(dy).all()):
        raise ArtifactError(f"{path}: du and dy must be finite")
    L = T - 1 if max_lag is None else min(max_lag, T - 1)
    need = parameters_per_time(L, n_u) + 2
    if M < need:
        raise ArtifactError(f"{path}: {M} records for {need - 2} unknowns per output time (lags 0..{L} of "
                            f"{n_u} inputs, and the intercept); at least {need} records, or a smaller "
                            "identify.max_lag")
    return du, dy


def _from_data(ctx: StageContext, path: Path, records, K: int, max_lag: int | None):
    """``soc identify --data FILE``: the least squares on recorded deviations (no model step)."""
    cfg, model = ctx.cfg, ctx.model
    N = cfg.horizon.steps
    du, dy = records
    M, T = du.shape[:2]
    L = T - 1 if max_lag is None else min(max_lag, T - 1)
    moments = Moments(T, T, model.n_u, model.n_y, L)
    for lo in range(0, M, 1024):
        moments.add(du[lo:lo + 1024], dy[lo:lo + 1024])
    fit = markov_lsq(moments)
    # the ROM's experiment horizon: outputs up to K = N + p - 1, zero where the records end
    rows = max(K + 1, T + 1)
    markov = np.zeros((rows, N, model.n_y, model.n_u))
    std = np.zeros_like(markov)
    markov[: T + 1] = fit.markov[:, :N]
    std[: T + 1] = fit.markov_std[:, :N]
    fit.markov, fit.markov_std = markov, std
    y_nom = np.asarray(ctx.read("nominal")["y"], float)
    impulse = float(np.sqrt(np.mean(du ** 2))) or 1.0
    attrs = {"experiments": "data", "data_file": path.name, "data_sha256": file_sha256(path),
             "data_records": int(M), "data_steps": int(T), "lsq_max_lag": int(L)}
    short = "" if T >= K else f"; records end at T = {T} < N + p - 1 = {K}: the last Hankel matrices are incomplete"
    what = f"{M} records of {path.name} ({T} steps, least squares{short})"
    return _Experiments(markov, y_nom, 0), _noisy_facts(fit, M, impulse, what, attrs)


def _initial_scale(markov: np.ndarray, g: np.ndarray, N: int, p: int, n_u: int) -> float:
    """``||h_u||_F / ||g||_F`` over the first ``2 p`` output times (at most ``N + p``): the
    initial spread's columns scaled to the inputs' (as the disturbance's) where the initial
    deviation is news, so that the order selection weighs them alike there. (Over all times, the
    response of a growing mode, |lambda|^k, would set the scale and bury the early columns under
    the rank tolerance; where it later outgrows the inputs' columns, tvera caps it,
    ``INITIAL_DOMINANCE``.)"""
    W = min(2 * p, N + p)
    h = np.linalg.norm(markov[:W, :N, :, :n_u])
    gn = np.linalg.norm(g[:W])
    return float(h / gn) if np.isfinite(h / gn) and h > 0 and gn > 0 else 1.0


def _propagated(A: np.ndarray, T: np.ndarray) -> np.ndarray:
    """``Phi(k, 0) T`` for ``k = 0 .. N``, ``(N+1, r, r_0)``."""
    out = np.empty((A.shape[0] + 1, *T.shape))
    out[0] = T
    for k in range(A.shape[0]):
        out[k + 1] = A[k] @ out[k]
    return out


def _disturbance_scale(markov: np.ndarray, N: int, p: int, n_u: int) -> float:
    """``||h_u||_F / ||h_w||_F`` over the entries TV-ERA reads (``k < N + p``, ``j < min(k, N)``):
    the factor that gives the disturbance's columns the inputs' energy in the Hankel SVD, so
    that neither dominates the basis (1 where either is all zero)."""
    below = np.tril(np.ones((N + p, N), dtype=bool), k=-1)
    h = markov[: N + p, :N][below]
    nu, nw = float(np.linalg.norm(h[..., :n_u])), float(np.linalg.norm(h[..., n_u:]))
    return nu / nw if nu > 0 and nw > 0 and np.isfinite(nu / nw) else 1.0


def _scaled(markov: np.ndarray, n_u: int, w_scale: float) -> np.ndarray:
    """``markov`` with its disturbance columns (``n_u ..``) times ``w_scale`` (no copy without them)."""
    if markov.shape[3] == n_u:
        return markov
    out = markov.copy()
    out[..., n_u:] *= w_scale
    return out


def _split_outputs(exp: MarkovExperiments, n_y: int) -> tuple[MarkovExperiments, MarkovExperiments]:
    """The experiments of ``[y; z]`` as the sensors' and the performance outputs' (same steps)."""
    y = MarkovExperiments(np.ascontiguousarray(exp.markov[:, :, :n_y]), np.ascontiguousarray(exp.y_nominal[:, :n_y]),
                          exp.model_steps)
    z = MarkovExperiments(np.ascontiguousarray(exp.markov[:, :, n_y:]), np.ascontiguousarray(exp.y_nominal[:, n_y:]),
                          0)
    return y, z


def _task_rom(cfg: Config, model, nominal, experiments: tuple, floor_y: float, stacking: "_Stacking"):
    """TV-ERA on ``[y; z]`` with ``z`` the model's performance outputs (the task is stated on
    them), as the POD path does (:func:`_stacked_rom`): the ROM's ``C``, ``C_z`` and the direct
    term ``D_z`` (from the impulse step itself, :func:`direct_term`), the stacked floor, and
    rom.h5's extra datasets and attributes. ``experiments``: the sensors' and the performance
    outputs' :class:`MarkovExperiments`; with disturbance channels their columns ``n_u ..`` are
    realized jointly (scaled by ``stacking.w_scale``) and come back as ``B_w``; with the initial
    spread's responses (``stacking.initial``, y's and z's) the ROM has its ``initial_factor``."""
    exp, exp_z = experiments
    ident = cfg.identify
    cap, max_lag, eps, n_u, w_scale = stacking.cap, stacking.max_lag, stacking.eps, stacking.n_u, stacking.w_scale
    N, n_y, n_c = cfg.horizon.steps, exp.y_nominal.shape[1], exp.markov.shape[3]
    n_z = exp_z.markov.shape[2]
    z_scale = max(float(np.abs(exp_z.y_nominal).max()), np.finfo(float).tiny)
    floor_z = roundoff_floor(z_scale, ident.impulse, ident.p, ident.q, n_z, n_c, eps=eps) * max(1.0, w_scale)
    initial = stacking.initial
    h_y, h_z = _scaled(exp.markov, n_u, w_scale), _scaled(exp_z.markov, n_u, w_scale)
    if not np.any(exp_z.markov) and (initial is None or not np.any(initial[1])):
        rz = tvera(h_y, N, ident.p, ident.q, rank_tol=ident.rank_tol, floor=floor_y, order=cap,
                   initial=None if initial is None else initial[0])
        C_z, scales, floor = np.zeros((N + 1, n_z, rz.r)), np.array([1.0, 1.0]), floor_y
    else:
        rz, scales = tvera_stacked([h_y, h_z], N, ident.p, ident.q, rank_tol=ident.rank_tol,
                                   floors=[floor_y, floor_z], order=cap, initial=initial)
        C_z = rz.C[:, n_y:]
        floor = float(np.sqrt((floor_y / scales[0]) ** 2 + (floor_z / scales[1]) ** 2))
    D_z = direct_term(model, nominal.states[:N], nominal.u, ident.impulse, central=ident.difference == "central",
                      max_rollouts=batch_limit(ident.batch_size, model.n_x, "identify.batch_size"))
    B_w = None if n_c == n_u else np.ascontiguousarray(rz.B[:, :, n_u:] / w_scale)
    rom = ROM(A=rz.A, B=np.ascontiguousarray(rz.B[:, :, :n_u]), C=rz.C[:, :n_y], order=rz.order,
              singular_values=rz.singular_values, C_z=np.ascontiguousarray(C_z), D_z=D_z, B_w=B_w,
              initial_factor=rz.initial_factor)
    markov_z = np.ascontiguousarray(exp_z.markov[: N + 1, :, :, :n_u])
    err_z = markov_rel_error(rom.markov(performance=True), markov_z, N, max_lag)
    data = {
        "C_z": (rom.C_z, "time,performance,rom"),
        "D_z": (D_z, "time,performance,input"),
        "markov_z": (markov_z, "time,time,performance,input"),
        "z_nominal": (exp_z.y_nominal, "time,performance"),
    }
    attrs = {
        "performance_outputs": "model", "performance_count": int(n_z),
        "output_scale_y": float(scales[0]), "output_scale_z": float(scales[1]),
        "roundoff_floor_y": floor_y, "roundoff_floor_z": floor_z, "markov_z_rel_error": err_z,
    }
    return rom, floor, data, attrs


@dataclasses.dataclass(frozen=True)
class _Stacking:
    """What every window's :func:`_stacked_rom` shares: ``max |x_nominal|`` (the field's round-off
    scale), the order cap (None: auto), the lag window (None: every lag), the model's machine
    epsilon, its inputs ``n_u``, the disturbance columns' scale (1 without them) and the initial
    spread's responses of y and z (scaled as the inputs'), or None."""

    x_scale: float
    cap: int | None
    max_lag: int | None
    eps: float
    n_u: int
    w_scale: float
    initial: tuple | None = None


def _stacked_rom(cfg: Config, exp, pe, floor_y: float, p: int, q: int, stacking: _Stacking):
    """TV-ERA on the outputs ``[y; z]`` (``identify.performance_outputs``): the ROM (its sensor rows
    ``C``, its performance outputs ``C_z`` and their POD basis), the stacked floor, and rom.h5's
    extra datasets and attributes.

    Each block is scaled by its Frobenius norm (:func:`~..numerics.identification.tvera.tvera_stacked`), so
    the n_y sensors and the r_z field modes weigh alike in the Hankel SVD. The z block's round-off
    floor is :func:`roundoff_floor` with ``max |x_nominal|`` for ``max |y|``: a coefficient
    ``u' dx`` of a unit vector ``u`` carries about the round-off of one state's difference.
    ``initial``: the initial spread's responses of y and z (scaled as the inputs'), or None.
    """
    ident = cfg.identify
    N, n_y = cfg.horizon.steps, exp.y_nominal.shape[1]
    x_scale, cap, max_lag, eps = stacking.x_scale, stacking.cap, stacking.max_lag, stacking.eps
    n_u, w_scale, initial = stacking.n_u, stacking.w_scale, stacking.initial
    pod = pe.pod
    r_z = pod.U.shape[1]
    if r_z == 0:
        raise NumericalError("identify: the impulse experiments move no state (POD of an all-zero field); "
                             "check the impulse size, or drop identify.performance_outputs")
    floor_z = roundoff_floor(x_scale, ident.impulse, p, q, r_z, exp.markov.shape[3], eps=eps) * max(1.0, w_scale)
    rz, scales = tvera_stacked([_scaled(exp.markov, n_u, w_scale), _scaled(pe.markov_z, n_u, w_scale)], N,
                               p, q, rank_tol=ident.rank_tol, floors=[floor_y, floor_z], order=cap,
                               initial=initial)
    rom = ROM(A=rz.A, B=rz.B, C=rz.C[:, :n_y], order=rz.order, singular_values=rz.singular_values,
              C_z=rz.C[:, n_y:], pod_basis=pod.U, initial_factor=rz.initial_factor)
    err_z = markov_rel_error(rom_markov(rom.A, rom.B[:, :, :n_u], rom.C_z), pe.markov_z[: N + 1, :, :, :n_u],
                             N, max_lag)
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
        problem: Problem | None = None, executor: Executor | None = None,
        data: str | Path | None = None) -> StageResult:
    """Run the identify stage: reads ``nominal.h5``, writes ``rom.h5``.

    ``data``: identify from the recorded deviations in this NPZ or HDF5 file (``du (M, T, n_u)``,
    ``dy (M, T+1, n_y)`` around nominal.h5's ``u`` and ``y``) instead of experiments on the model;
    rom.h5 records the file's sha256 (``data_sha256``).
    """
    if data is not None:
        data = Path(data)
    compute = _compute if data is None else functools.partial(_compute, data=data)
    return run_stage("identify", cfg, run_dir, progress, force, check, compute, problem, executor)

