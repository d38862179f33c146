"""Stage 4, ``soc evaluate``: Monte Carlo on the true black box -> evaluation.h5, summary.json,
report.md, figures/."""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..artifacts import SpillFile, read_artifact
from ..config import Config
from ..errors import ConfigError, NumericalError
from ..executors import Executor
from ..numerics.control.controllers import CONTROLLERS, ControllerInputs
from ..numerics.simulation.montecarlo import COST_PARTS, MonteCarloStats, RunPlan, simulate
from ..progress import QUIET, Progress
from . import chance
from .common import StageContext, StageOutput, StageResult, batch_limit, naming, release_memory, run_stage
from .design import control_weight_key
from ..numerics.linear import Nominal
from .linear import gains_from, noise_of, nominal_from, rom_from
from .optimize import miss_warning, nominal_check
from .preflight import check_stage
from .problem import Problem

__all__ = ["run", "check", "summary_dict", "strict_json", "nominal_notes"]

# The config keys behind what a controller's build names in its errors (the oracle's Riccati
# recursions: its Q is the cost's state term, its R the design's, its P_0 the initial spread).
_KEYS = {
    "Q": "cost.transient_weight/hold_weight", "Q_N": "cost.hold_weight", "R": "design.control_weight",
    "P_0": "noise.initial_cov", "W": "noise.process_cov", "V": "noise.measurement_cov",
}


# The config key that makes identify give the ROM each feature a controller may need
# (ControllerSpec.needs): key, an example value, whether the config sets it.
_ROM_FEATURE_KEYS = {
    "performance_outputs": ("identify.performance_outputs", "e.g. {kind: pod, modes: 10}",
                            lambda cfg: cfg.identify.performance_outputs is not None),
}


def strict_json(value):
    """``value`` with every non-finite float replaced by None (JSON has no Infinity or NaN), numpy
    scalars and arrays made plain; dicts, lists and tuples walked."""
    if isinstance(value, dict):
        return {str(k): strict_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict_json(v) for v in value]
    if isinstance(value, np.ndarray):
        return strict_json(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if np.isfinite(value) else None
    return value


def nominal_notes(cost, nom: Nominal, dt: float) -> tuple[list[str], dict]:
    """The check of the planned nominal against the task in force now (optimize.nominal_check)
    and its warning. Recomputed here rather than read from nominal.h5: ``cost.band`` only scores
    runs, so a new band reruns evaluate alone and must be judged against the nominal afresh."""
    check = nominal_check(cost, nom.states, nom.u, dt)
    return [w for w in (miss_warning(check),) if w is not None], check


def summary_dict(cfg: Config, stats: dict[str, MonteCarloStats], rom, timing: dict[str, float],
                 seconds: dict[str, float], saturate: bool, notes: tuple[list[str], dict] | None = None,
                 model_time: dict[str, float] | None = None) -> dict:
    """The machine-readable headline metrics (docs/design.md "summary.json"): strict JSON, a value
    that is undefined (a timing never measured) is null."""
    controllers = {}
    for name, st in stats.items():
        controllers[name] = {
            "expected_cost": float(st.cost.mean()),
            "cost_std": float(st.cost.std(ddof=1)) if st.cost.size > 1 else 0.0,
            "in_band_fraction": None if st.in_band is None else float(st.in_band.mean()),
            "rms_error": st.rms_error,
            "saturated_fraction": st.saturated_fraction,
            "seconds": float(seconds[name]),
        }
        if st.cost_parts_mean is not None:
            controllers[name]["cost_parts"] = st.cost_parts_mean
        if st.constraint_violation_fraction is not None:   # the task bounds its performance outputs
            controllers[name]["constraint_violation_fraction"] = st.constraint_violation_fraction
        if st.tracking_rms_error is not None:              # the task is stated on its performance outputs
            controllers[name]["tracking_rms_error"] = st.tracking_rms_error
        if st.rate_violation_fraction is not None:         # the task limits the moves' rate
            controllers[name]["rate_violation_fraction"] = st.rate_violation_fraction
        summarize = CONTROLLERS[name].summarize
        controllers[name].update(summarize(st.extras, st.cost.size) if summarize is not None else st.extras)
    out = {
        "controllers": controllers,
        "rom": {"order": int(np.max(rom["order"])), "markov_rel_error": float(rom.attrs["markov_rel_error"])},
        "runs": cfg.evaluate.runs,
        "seed": cfg.evaluate.seed,
        "saturate": saturate,
        "timing_s": timing,
    }
    if model_time is not None:   # seconds inside the model's step and observe, per stage
        out["model_time_s"] = model_time
    if notes is not None:
        warnings, check = notes
        miss = check if check is not None and (check.get("miss") or 0) > 0 else None
        out["warnings"] = [f"optimize: {w}" for w in warnings]
        out["nominal_misses_band"] = None if miss is None else {
            k: miss.get(k) for k in ("band", "max_deviation", "miss", "at_time", "at_state", "hold_state_share",
                                     "hold_control_share", "control_weight", "suggested_control_weight",
                                     "inputs_at_bounds")}
        if check is not None:
            out["nominal_cost_parts"] = check.get("cost_parts")
    return strict_json(out)


def saturation_bounds(cfg: Config, problem: Problem) -> tuple[np.ndarray | None, np.ndarray | None] | None:
    """The bounds the applied commands are clipped to, or None (``evaluate.saturate``)."""
    cost = problem.cost
    has_bounds = cost.u_lower is not None or cost.u_upper is not None
    saturate = cfg.evaluate.saturate
    if saturate == "auto":
        saturate = has_bounds
    if saturate and not has_bounds:
        raise ConfigError("evaluate.saturate: true, but the task has no control bounds to clip to "
                          "(set cost.u_lower / cost.u_upper, or saturate: false)")
    return (cost.u_lower, cost.u_upper) if saturate else None


def check(cfg: Config, problem: Problem) -> None:
    """Refuse a full-order controller too large to form, batches that cannot fit, and saturation
    without bounds."""
    ev = cfg.evaluate
    n_x = problem.model.n_x
    saturation_bounds(cfg, problem)
    for name in ev.controllers:
        for need, why in CONTROLLERS[name].needs.items():
            key, example, present = _ROM_FEATURE_KEYS[need]
            if not present(cfg):
                raise ConfigError(f"evaluate.controllers: {name} {why}, which needs {key} ({example}); "
                                  f"set it or drop {name}")
    if "mpc" in ev.controllers and problem.cost.rate_limit is not None:
        bounded = problem.cost.performance is not None and problem.cost.performance.bounded
        other = ("output bounds (cost.performance_lower/upper)" if bounded else
                 "actuator bounds in force (cost.u_lower/u_upper with evaluate.saturate)"
                 if saturation_bounds(cfg, problem) is not None else None)
        if other is not None:
            raise ConfigError(f"cost.rate_limit: mpc holds a rate limit only on moves without {other}, for now; "
                              "set evaluate.saturate: false, drop the bounds, or drop mpc")
    batch_limit(ev.batch_size, n_x, "evaluate.batch_size")
    check_stage(cfg, problem.model, "evaluate")   # memory; a full-order controller against oracle_max_states


# A controller's state-sized results (state_mean, error_mean, error_std, first_run_error: four
# (N+1, n_x) arrays) above this many bytes go to a SpillFile as soon as its runs are done, so
# evaluate holds one controller's at a time (at 10^6 states and 61 steps each is 0.5 GB).
SPILL_BYTES = 64 * 2**20


def _state_fields(name: str, st: MonteCarloStats, x_nom: np.ndarray, spill: SpillFile | None) -> dict:
    """A controller's state-sized datasets: in memory, or (``spill`` a SpillFile) on disk, the
    statistics' own arrays then dropped (their values are the same either way)."""
    if spill is None:
        return {"state_mean": x_nom + st.error_mean, "state_std": st.error_std, "error_mean": st.error_mean,
                "error_std": st.error_std, "first_run_error": st.first_run_error}
    # each under its name in evaluation.h5, so that the spill file becomes the artifact (artifacts.py)
    out = {"state_mean": spill.put_sum(f"{name}/state_mean", x_nom, st.error_mean, "time,state"),
           "state_std": spill.put(f"{name}/state_std", st.error_std, "time,state"),
           "error_mean": spill.put(f"{name}/error_mean", st.error_mean, "time,state"),
           "error_std": spill.put(f"{name}/error_std", st.error_std, "time,state"),
           "first_run_error": spill.put(f"{name}/first_run_error", st.first_run_error, "time,state")}
    # MonteCarloStats.rms_error reads only the size of error_mean
    st.error_mean, st.error_std, st.first_run_error = out["error_mean"], out["error_std"], out["first_run_error"]
    return out


def _compute(ctx: StageContext) -> StageOutput:
    cfg, problem, model = ctx.cfg, ctx.problem, ctx.model
    ev, cost = cfg.evaluate, problem.cost
    N = cfg.horizon.steps
    n_x = model.n_x
    # the nominal's belief (two (N+1, n_x) arrays) is the report's, read lazily there
    nominal = ctx.read("nominal", on_disk=("belief_mean", "belief_std"))
    rom, gains = ctx.read("rom"), ctx.read("gains")
    nom = nominal_from(nominal, problem, states=True)
    linear = rom_from(rom, problem)
    designed = gains_from(gains, linear)
    noise = noise_of(problem)
    x_nom = nom.x
    # Per run the batch holds a few state-sized arrays; the budget bounds their total.
    batch = batch_limit(ev.batch_size, n_x, "evaluate.batch_size")
    bounds = saturation_bounds(cfg, problem)

    stats: dict[str, MonteCarloStats] = {}
    predicted: dict = {}
    seconds: dict[str, float] = {}
    timing: dict[str, float] = {}
    shared = ControllerInputs(
        model=model, nominal=nom, rom=linear, gains=designed, noise=noise, cost=cost, R=problem.R,
        bounds=bounds, settings=ev, spread=ctx.executor.spread(),
    )
    plan = RunPlan(ev.runs, ev.seed, batch, bounds)
    # each controller's state-sized results, parked on disk when they are large (SPILL_BYTES)
    spill = ctx.spill_file() if 4 * x_nom.nbytes > SPILL_BYTES else None
    fields: dict[str, dict] = {}
    for name in ev.controllers:
        spec = CONTROLLERS[name]
        t_build = time.perf_counter()
        build_task = ctx.progress.task(spec.build_task, spec.build_total(N)) if spec.build_task else None
        inputs = shared if build_task is None else replace(
            shared, progress=lambda done, total, phase="": build_task.update(done, phase))
        with naming({**_KEYS, "R": control_weight_key(cfg)}, what=name):
            controller, build_steps = spec.build(inputs)
        if build_task is not None:
            build_task.close()
            timing[spec.build_task] = time.perf_counter() - t_build
        if cfg.cost.band_probability is not None and spec.feedback:
            # on the ROM as the plant; not a controller that steps the black box itself
            predicted[name] = None if hasattr(controller, "with_model") else \
                chance.predict_for(cfg, problem, controller, nom, linear, bounds,
                                   chance.PREDICT_RUNS if name == "closed_loop" else chance.OTHER_RUNS)
        t_run = time.perf_counter()
        task = ctx.progress.task(name, ev.runs)
        try:
            st = simulate(model, controller, nom, cost, noise, plan, progress=task.update, executor=ctx.executor)
        except NumericalError as err:
            # a diverged run stops the stage (nothing is written): its cost, and every mean over
            # runs that includes it, is not a number; the message names the controller
            task.close()
            raise type(err)(f"evaluate: controller {name}: {err}") from None
        task.close()
        st.model_steps += build_steps
        stats[name] = st
        fields[name] = _state_fields(name, st, x_nom, spill)
        if spill is not None:
            release_memory(lasting=False)    # the spilled arrays' heap, before the next controller's
                                             # (its sums over runs reuse this one's: buffers.py)
        seconds[name] = time.perf_counter() - t_run

    wall = ctx.seconds()
    model_time = {stage: float(art.attrs.get("model_time_s", float("nan")))
                  for stage, art in (("optimize", nominal), ("identify", rom), ("design", gains))}
    model_time["evaluate"] = ctx.model_seconds()
    datasets: dict = {}
    for name, st in stats.items():
        state = fields[name]
        group = {
            "state_mean": (state["state_mean"], "time,state"),
            "state_std": (state["state_std"], "time,state"),
            "error_mean": (state["error_mean"], "time,state"),
            "error_std": (state["error_std"], "time,state"),
            "first_run_error": (state["first_run_error"], "time,state"),
            "control_mean": (st.control_mean, "time,input"),
            "control_std": (st.control_std, "time,input"),
            "cost": (st.cost, "run"),
            "saturated": (st.saturated / ev.runs, "time,input"),
        }
        if st.cost_parts is not None:
            group["cost_parts"] = (st.cost_parts, "run,part")
        if st.in_band is not None:
            group["in_band"] = (st.in_band, "run")
        if st.in_band_count is not None:
            group["in_band_share"] = (st.in_band_count / ev.runs, "time")
        datasets[name] = group
    t_grid = np.arange(N + 1) * model.dt
    coords = model.coords if model.coords is not None else np.arange(n_x, dtype=float)
    datasets["time"] = (t_grid, "time")
    datasets["coords"] = (coords, "state" if coords.ndim == 1 else "state,dim")
    datasets["target"] = (cost.target, "state")
    timing = {
        "optimize": float(nominal.attrs.get("wall_time_s", float("nan"))),
        "identify": float(rom.attrs.get("wall_time_s", float("nan"))),
        "design": float(gains.attrs.get("wall_time_s", float("nan"))),
        "evaluate": float(wall),
        **timing,
    }
    summary = summary_dict(cfg, stats, rom, timing, seconds, bounds is not None,
                           nominal_notes(problem.cost, nom, model.dt), model_time)
    if cfg.cost.band_probability is not None:
        summary = chance.summarize(cfg, summary, predicted, nominal.attrs)
    attrs = {
        "runs": ev.runs, "controllers": json.dumps(list(ev.controllers)), "saturate": bounds is not None,
        "controller_labels": json.dumps({name: CONTROLLERS[name].label for name in ev.controllers}),
        "model_steps": int(sum(st.model_steps for st in stats.values())), "wall_time_s": float(wall),
        "model_time_s": model_time["evaluate"],
        "summary_json": json.dumps(summary, allow_nan=False),
        "cost_parts": json.dumps(list(COST_PARTS)),
        "band": float("nan") if cost.band is None else cost.band,
        "hold_start": float(t_grid[np.argmax(cost.hold)]) if cost.hold.any() else float("nan"),
        "dt": model.dt,
        "coords_unit": model.coords_unit,
        "grid_shape": json.dumps(list(model.grid_shape) if model.grid_shape is not None else []),
        "state_name": model.state_name,
        "state_unit": model.state_unit,
        "input_name": model.input_name,
        "input_names": json.dumps(model.input_names),
        "output_names": json.dumps(model.output_names),
        "model_label": model.label,
        "cost_resolved": json.dumps(problem.cost_settings),
    }
    files = {"summary.json": (json.dumps(summary, indent=2, allow_nan=False) + "\n").encode()}

    def render(staged: Path, sha256: str) -> dict[str, bytes]:
        """report.md and figures/, drawn from the staged evaluation.h5 (published with it; its
        sha256 as the staging computed it, or "" while a large one's is still being made beside
        the drawing: not hashed again)."""
        from ..report.load import LAZY_BYTES, build_run
        from ..report.render import render_files

        arts = {"nominal": nominal, "rom": rom, "gains": gains,
                "evaluation": read_artifact(staged, "evaluation", lazy_bytes=LAZY_BYTES, hashed=sha256)}
        return render_files(build_run(ctx.run_dir, arts, summary), progress=ctx.progress)

    lines = [f"evaluate: {ev.runs} runs per controller, {wall:.1f} s -> {ctx.path}"]
    for name, m in summary["controllers"].items():
        band = "n/a" if m["in_band_fraction"] is None else f"{m['in_band_fraction']:.1%}"
        lines.append(f"  {name:<12} expected cost {m['expected_cost']:10.4g} (std {m['cost_std']:.3g}), "
                     f"in band {band}, rms error {m['rms_error']:.3g}"
                     + (f", saturated {m['saturated_fraction']:.1%}" if bounds is not None else "")
                     + (f", tracking rms {m['tracking_rms_error']:.3g}" if "tracking_rms_error" in m else "")
                     + (f", output bounds violated {m['constraint_violation_fraction']:.2%} of run-steps"
                        if "constraint_violation_fraction" in m else "")
                     + (f", rate limit exceeded {m['rate_violation_fraction']:.2%} of moves"
                        if "rate_violation_fraction" in m else ""))
    for name, m in summary["controllers"].items():
        if m.get("predicted_in_band_fraction") is not None:
            lines.append(f"  {name:<12} predicted in band {m['predicted_in_band_fraction']:.1%} "
                         f"(a Monte Carlo on the ROM, cost.band_probability {cfg.cost.band_probability:g})")
    miss = summary.get("nominal_misses_band")
    if miss is not None:
        lines.append(f"  warning: the planned nominal misses the band ± {miss['band']:.3g} over the hold by up to "
                     f"{miss['miss']:.3g} (optimize's warning; summary.json nominal_misses_band)")
    from ..report.render import REPORT_FILES

    return StageOutput(datasets, attrs, "\n".join(lines), seed=ev.seed, files=files,
                       render=render if ev.figures else None, candidates=REPORT_FILES)


def run(cfg: Config, run_dir: str | Path, progress: Progress = QUIET, force: bool = False,
        problem: Problem | None = None, executor: Executor | None = None) -> StageResult:
    """Run the evaluate stage: reads nominal.h5, rom.h5, gains.h5; writes evaluation.h5,
    summary.json, report.md and figures/."""
    return run_stage("evaluate", cfg, run_dir, progress, force, check, _compute, problem, executor)

