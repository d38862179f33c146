"""The text of report.md: what was done, the metrics, the ROM, the optimizer, timing, the figures
with their captions, and a reading of the numbers generated from them.

Controller names and labels, the state's name and unit all come from the run (:mod:`.load`);
the prose compares the controllers it knows by role (ROM-LQG, open loop, oracle) and lists any
other one against the ROM-LQG.
"""

from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np

from ..facts import STAGES as STAGE_FACTS
from ..numerics.control.controllers import CONTROLLERS
from .load import CLOSED_LOOP, OPEN_LOOP, ORACLE, Run, finite_or_none

__all__ = ["markdown"]

STAGES = tuple(s.name for s in STAGE_FACTS)
# Timings measured inside a stage, shown under it and not added to the total again: the build
# phases of the controllers (the oracle's linearization), which the evaluate stage times.
NESTED_TIMING = {spec.build_task: ("evaluate", spec.build_task.replace("_", " "))
                 for spec in CONTROLLERS.values() if spec.build_task}


def _g(value: Any, digits: int = 4) -> str:
    v = finite_or_none(value)
    return "n/a" if v is None else f"{v:.{digits}g}"


def _pct(value: Any) -> str:
    v = finite_or_none(value)
    return "n/a" if v is None else f"{100.0 * v:.1f}%"


def _steps(value: Any) -> str:
    v = finite_or_none(value)
    return "—" if v is None else f"{int(v):,}"


def _matrix_text(spec: Any, n: int, symbol: str) -> str:
    if spec is None:
        return f"{symbol} = 0"
    if isinstance(spec, (int, float)):
        return f"{symbol} = {spec:g}·I_{n}"
    if spec == "model":   # noise.initial_cov: model
        return f"{symbol} = F F' from the model's initial_spread()"
    arr = np.asarray(spec, float)
    if arr.ndim == 1:
        shown = ", ".join(f"{v:g}" for v in arr[:6]) + (", ..." if arr.size > 6 else "")
        return f"{symbol} = diag({shown})"
    return f"{symbol} = a full {arr.shape[0]}x{arr.shape[1]} matrix (trace {np.trace(arr):g})"


def _what_was_done(run: Run) -> list[str]:
    noise = run.config.get("noise", {}) or {}
    horizon = run.N * run.dt
    controllers = ", ".join(run.label(c) for c in run.controllers)
    task = ""
    if run.band is not None:
        start = f"from t = {run.hold_start:g} s" if run.hold_start is not None else "over the horizon"
        target = np.unique(run.target)
        tgt = f"{target[0]:g}" if target.size == 1 else "the target"
        if run.band_subject == "every performance output":
            tgt = "its reference"
        task = (f" The task is to bring {run.band_subject} to {tgt} ± {run.band:g} {run.state_unit}".rstrip()
                + f" and hold it there {start} to the end.")
    method = run.nominal.attrs.get("method", "?")
    others = [run.label(c) for c in run.controllers if c != CLOSED_LOOP]
    return [
        "## What was done",
        "",
        f"The model `{run.model_label}` is a black-box simulator with n_x = {run.n_x} states, n_u = {run.n_u} "
        f"inputs and n_y = {run.n_y} outputs, controlled over N = {run.N} steps of dt = {run.dt:g} s "
        f"({horizon:g} s). Process noise "
        f"({_matrix_text(noise.get('process_cov'), run.n_u, 'W')}) is added to the controls, measurement noise "
        f"({_matrix_text(noise.get('measurement_cov'), run.n_y, 'V')}) to the outputs, and the initial state is "
        f"uncertain ({_matrix_text(noise.get('initial_cov'), run.n_x, 'Σ_0')}).{task} Each controller "
        f"({controllers}) was run {run.runs} times (seed {run.summary.get('seed', '?')}) on the true nonlinear "
        f"simulator, with the same noise for every controller.",
        "",
        "The separation-based method takes four steps:",
        "",
        f"1. **Optimize**: a noise-free open-loop control is optimized in belief space, the belief being "
        f"propagated through the simulator by an ensemble Kalman filter (`{method}`).",
        "2. **Identify**: impulse experiments around that nominal trajectory give the time-varying Markov "
        "parameters, from which the time-varying eigensystem realization algorithm (TV-ERA) builds a "
        "reduced-order linear model (ROM).",
        "3. **Design**: an LQR controller and a Kalman filter are computed on the small ROM (two r x r Riccati "
        "recursions instead of n_x x n_x ones).",
        "4. **Evaluate**: the resulting LQG feedback around the nominal is run with noise on the true simulator"
        + (f" and compared with {', '.join(others)}." if others else "."),
        "",
        "The controllers:",
        "",
        *[f"- {run.label(c)}, `{c}`: {CONTROLLERS[c].summary}." for c in run.controllers if c in CONTROLLERS],
        "",
    ]


# Metrics the evaluate stage may add per controller: summary key -> (column, format, legend).
# A column is shown when any controller has its key.
OPTIONAL_METRICS: dict[str, tuple[str, Callable[[Any], str], str]] = {
    "seconds": ("time [s]", lambda v: _g(v, 3), "*time*: wall time of the controller's Monte Carlo runs."),
    "saturated_fraction": ("saturated", _pct, "*saturated*: the share of applied control values clipped to the "
                                              "input bounds."),
    "replans_mean": ("replans", lambda v: _g(v, 3), "*replans*: replans per run, averaged over the runs."),
    "replan_seconds": ("replanning [s]", lambda v: _g(v, 3), "*replanning*: wall time spent re-solving plans "
                                                             "(part of *time*)."),
    "qp_iterations_mean": ("QP iterations", lambda v: _g(v, 3), "*QP iterations*: box-QP solver iterations per "
                                                                "run and step (0 where no bound binds)."),
}


def _metrics(run: Run) -> list[str]:
    m = run.summary["controllers"]
    extra = [key for key in OPTIONAL_METRICS if any(key in m[c] for c in run.controllers)]
    head = ["controller", "expected cost ± std", "in band", "rms error"] + [OPTIONAL_METRICS[k][0] for k in extra]
    lines = ["## Results", "", "| " + " | ".join(head) + " |", "|---" + "|---:" * (len(head) - 1) + "|"]
    for c in run.controllers:
        mc = m[c]
        name = f"`{c}`" if run.label(c) == c else f"{run.label(c)}, `{c}`"   # labels may end in parentheses
        cells = [name, f"{_g(mc.get('expected_cost'))} ± {_g(mc.get('cost_std'), 3)}",
                 _pct(mc.get("in_band_fraction")), _g(mc.get("rms_error"), 3)]
        cells += [OPTIONAL_METRICS[k][1](mc.get(k)) for k in extra]
        lines.append("| " + " | ".join(cells) + " |")
    band = (f"{run.band_subject} within target ± {run.band:g} at every step of the hold window"
            if run.band is not None else "n/a here: the config defines no band")
    lines += [
        "",
        "- *expected cost*: the task cost (state and control terms) realized on the true state, averaged over "
        "the runs; ± its standard deviation over runs.",
        f"- *in band*: the share of runs that met the task ({band}).",
        "- *rms error*: root mean square over runs, time and states of x_k - x_nominal_k, the deviation the "
        "feedback exists to remove.",
    ]
    lines += [f"- {OPTIONAL_METRICS[k][2]}" for k in extra]
    return lines + [""]


COST_PARTS = ("state_transient", "state_hold", "control_transient", "control_hold")


def _parts_of(run: Run, name: str) -> dict | None:
    """A controller's mean cost parts: summary.json's, else the means of evaluation.h5's dataset."""
    parts = run.summary["controllers"][name].get("cost_parts")
    if isinstance(parts, dict) and all(k in parts for k in COST_PARTS):
        return parts
    g = run.group(name)
    if g is not None and "cost_parts" in g:
        arr = np.asarray(g["cost_parts"], float)
        if arr.ndim == 2 and arr.shape[1] == len(COST_PARTS):
            return dict(zip(COST_PARTS, arr.mean(axis=0)))
    return None


def _cost_parts_section(run: Run) -> list[str]:
    """The expected cost split into its state and control terms, before and within the hold."""
    rows = [(run.label(c) if run.label(c) == c else f"{run.label(c)}, `{c}`", _parts_of(run, c))
            for c in run.controllers]
    nominal = run.summary.get("nominal_cost_parts")
    if isinstance(nominal, dict) and all(k in nominal for k in COST_PARTS):
        rows.append(("planned nominal (noise-free)", nominal))
    rows = [(n, p) for n, p in rows if p is not None]
    if not rows:
        return []
    hold = f"t ≥ {run.hold_start:g} s" if run.hold_start is not None else "the hold window"
    lines = ["## Where the cost comes from", "",
             "| controller | state, transient | state, hold | control, transient | control, hold | total |",
             "|---|---:|---:|---:|---:|---:|"]
    for name, p in rows:
        values = [finite_or_none(p[k]) for k in COST_PARTS]
        total = sum(v for v in values if v is not None)
        share = [f"{_g(v)} ({100 * v / total:.0f}%)" if v is not None and total > 0 else _g(v) for v in values]
        lines.append(f"| {name} | " + " | ".join(share) + f" | {_g(total)} |")
    lines += ["", f"The task cost's state term (the weighted mean square error over the states) and control term "
              f"(control_weight · ‖u‖²), before and within the hold window ({hold}), averaged over the runs; "
              "percentages of each row's total.", ""]
    return lines


def _warnings_section(run: Run) -> list[str]:
    warnings = [str(w) for w in (run.summary.get("warnings") or [])]
    if not warnings:
        return []
    return ["## Warnings", "", *[f"- {w}" for w in warnings], ""]


def _rom_section(run: Run) -> list[str]:
    a = run.rom.attrs
    order = np.asarray(run.rom["order"], int)
    k_max = int(np.argmax(order == order.max()))
    return [
        "## Reduced-order model",
        "",
        f"- order: max r = {order.max()} (of n_x = {run.n_x} states); over time it ranges from {order.min()} to "
        f"{order.max()} (reached at k = {k_max}, t = {run.time[k_max]:g} s)",
        f"- Markov parameters: relative error of the ROM against the experiments {_g(a.get('markov_rel_error'), 3)}",
        f"- Hankel blocks: p = {a.get('p')}, q = {a.get('q')}; impulse {_g(a.get('impulse'))}; order "
        f"`{a.get('order_setting', 'auto')}` with rank_tol = {_g(a.get('rank_tol'), 3)} and round-off floor "
        f"{_g(a.get('roundoff_floor'), 3)}",
        "",
    ]


def _optimizer_section(run: Run) -> list[str]:
    a = run.nominal.attrs
    history = np.asarray(run.nominal["cost_history"], float)
    status = "converged" if a.get("converged") else "not converged"
    message = f" ({a['message']})" if a.get("message") else ""
    return [
        "## Optimizer",
        "",
        f"- method `{a.get('method', '?')}`, {a.get('iterations', history.size - 1)} iterations, {status}{message}",
        f"- nominal cost {_g(history[0] if history.size else None)} -> {_g(a.get('cost', history[-1] if history.size else None))}",
        f"- model steps {_steps(a.get('model_steps'))}",
        "",
    ]


def _timing_section(run: Run) -> list[str]:
    timing = run.summary.get("timing_s", {}) or {}
    steps = {s.name: run.artifacts[s.kind].attrs.get("model_steps") for s in STAGE_FACTS}
    lines = ["## Timing", "", "| stage | wall time [s] | model steps |", "|---|---:|---:|"]
    stages = list(STAGES) + [s for s in timing if s not in STAGES and s not in NESTED_TIMING]
    for stage in stages:
        lines.append(f"| {stage} | {_g(timing.get(stage), 3)} | {_steps(steps.get(stage))} |")
        for key, (parent, text) in NESTED_TIMING.items():
            if parent == stage and key in timing:
                lines.append(f"| └ {text} | {_g(timing[key], 3)} | — |")
    total_t = sum(v for v in (finite_or_none(timing.get(s)) for s in stages) if v is not None)
    total_s = sum(int(v) for v in (finite_or_none(steps.get(s)) for s in stages) if v is not None)
    lines += [f"| total | {total_t:.3g} | {total_s:,} |", "",
              "Model steps count black-box state steps (a batch of B states stepped once counts B)."]
    if any(key in timing for key in NESTED_TIMING):
        lines.append("Rows marked └ are part of the stage above them and not added to the total again.")
    return lines + [""]


def _relative(a: float, b: float) -> str:
    """``a`` relative to ``b`` as a signed percentage: one decimal, or two significant digits
    where one decimal would show a difference as ``+0.0%``."""
    if not b:
        return "n/a"
    rel = 100.0 * (a - b) / abs(b)
    if rel == 0.0:
        return "±0%"
    return f"{rel:+.1f}%" if abs(rel) >= 0.05 else f"{rel:+.2g}%"


def _significance(z: float | None) -> str:
    """The paired difference's size in standard errors, and whether it is measurable."""
    if z is None:
        return ""
    return f"{abs(z):.1f} paired standard errors" + ("" if abs(z) >= 2 else ", within the noise")


def _has_performance_outputs(run: Run) -> bool:
    """The ROM carries performance outputs (the field weighed through them), not the sensors only."""
    arrays = getattr(run.rom, "data", {}) or {}
    if "C_z" in arrays or "pod_basis" in arrays:
        return True
    return bool((run.config.get("identify") or {}).get("performance_outputs"))


def _paired_z(run: Run, a: str, b: str) -> float | None:
    """Mean cost difference in paired standard errors (every controller sees the same noise)."""
    ca, cb = (np.asarray(run.group(c)["cost"], float) for c in (a, b))
    if ca.shape != cb.shape or ca.size < 2:
        return None
    d = ca - cb
    se = d.std(ddof=1) / math.sqrt(d.size)
    return float(d.mean() / se) if se > 0 else None


def _max_deviation(run: Run, hold: np.ndarray) -> float:
    """max over the hold window and the states of |x_nominal - target|, one step at a time (no
    ``(N+1) x n_x`` temporary)."""
    x = run.nominal["x"]
    return max(float(np.abs(np.asarray(x[k], float) - run.target).max()) for k in np.flatnonzero(hold))


def _oracle_sentence(run: Run, cl: dict, orc: dict, z: float | None) -> str:
    """The ROM-LQG against the full-order oracle; each clause only where the numbers say it."""
    c_cl, c_orc = cl["expected_cost"], orc["expected_cost"]
    rel = _relative(c_cl, c_orc)
    zt = f" ({_significance(z)})" if z is not None else ""
    head = (f"Against the full-order LQG oracle on the exact linearization ({_g(c_orc)}), the closed-loop cost is "
            f"{rel}{zt}")
    if (z is not None and abs(z) < 2) or c_cl == c_orc:
        return head + ": no measurable difference."
    if c_cl < c_orc:
        return head + ("; the oracle is the best linear feedback only for the linearized dynamics and its own "
                       "quadratic weights, not for the nonlinear task cost, so it is a reference rather than a bound.")
    small = abs(c_cl - c_orc) < 0.01 * abs(c_orc)
    size = "a small but measurable price" if small else "the price"
    what = ("of the reduced model (its order and its performance outputs standing in for the whole state)"
            if _has_performance_outputs(run) else
            "of the reduced model and of weighting the sensors instead of the whole state")
    return head + f": {size} {what}."


def _saturation_sentence(run: Run, m: dict) -> str:
    """Saturation was on: what was clipped, or that nothing reached a bound."""
    clipped = [(c, m[c].get("saturated_fraction")) for c in run.controllers]
    clipped = [(c, f) for c, f in clipped if finite_or_none(f)]
    if not clipped:
        return ("Saturation was on (a command beyond the task's control bounds would have been clipped before the "
                "process noise entered), but no command reached a bound.")
    shares = ", ".join(f"{run.label(c)} {_pct(f)}" for c, f in clipped)
    return ("The actuators saturate: a command beyond the task's control bounds was clipped to them before the "
            f"process noise entered, and the filters were told the clipped command (share of commands clipped: "
            f"{shares}).")


def _reading(run: Run) -> list[str]:
    m = run.summary["controllers"]
    have = set(run.controllers)
    out = []
    if {CLOSED_LOOP, OPEN_LOOP} <= have:
        cl, ol = m[CLOSED_LOOP], m[OPEN_LOOP]
        z = _paired_z(run, CLOSED_LOOP, OPEN_LOOP)
        zt = f", {_significance(z)}" if z is not None else ""
        c_cl, c_ol = cl["expected_cost"], ol["expected_cost"]
        if z is not None and abs(z) < 2:
            verb = "does not measurably change the expected cost:"
        elif c_cl == c_ol:
            verb = "leaves the expected cost unchanged:"
        else:
            verb = "lowers the expected cost" if c_cl < c_ol else "raises the expected cost"
        text = (f"The ROM-based feedback {verb} from {_g(c_ol)} (open loop) to {_g(c_cl)} "
                f"({_relative(c_cl, c_ol)}{zt}) and its spread over runs from {_g(ol['cost_std'], 3)} to "
                f"{_g(cl['cost_std'], 3)}; the rms deviation from the nominal goes from {_g(ol['rms_error'], 3)} to "
                f"{_g(cl['rms_error'], 3)}.")
        fcl, fol = finite_or_none(cl.get("in_band_fraction")), finite_or_none(ol.get("in_band_fraction"))
        if fcl is not None and fol is not None:
            text += f" {_pct(fcl)} of closed-loop runs meet the task, against {_pct(fol)} in open loop."
        out.append(text)
    if {CLOSED_LOOP, ORACLE} <= have:
        out.append(_oracle_sentence(run, m[CLOSED_LOOP], m[ORACLE], _paired_z(run, CLOSED_LOOP, ORACLE)))
    others = [c for c in run.controllers if c not in (CLOSED_LOOP, OPEN_LOOP, ORACLE)]
    if others and CLOSED_LOOP in have:
        parts = []
        for c in others:
            z = _paired_z(run, c, CLOSED_LOOP)
            zt = f", {_significance(z)}" if z is not None else ""
            parts.append(f"of {run.label(c)} is {_g(m[c]['expected_cost'])} "
                         f"({_relative(m[c]['expected_cost'], m[CLOSED_LOOP]['expected_cost'])}{zt})")
        out.append(f"Against the ROM-LQG closed loop ({_g(m[CLOSED_LOOP]['expected_cost'])}), the expected cost "
                   f"{'; '.join(parts)}.")
    if run.summary.get("saturate"):
        out.append(_saturation_sentence(run, m))
    order = int(np.max(run.rom["order"]))
    out.append(f"The ROM has order {order} for {run.n_x} states and reproduces the experimental Markov "
               f"parameters to a relative error of {_g(run.rom.attrs.get('markov_rel_error'), 2)}.")
    if run.band is not None and run.hold_start is not None:
        hold = run.time >= run.hold_start - 1e-9 * max(1.0, run.dt)
        if hold.any():
            dev = _max_deviation(run, hold)
            inside = "inside" if dev <= run.band else "outside"
            out.append(f"The noise-free nominal deviates from the target by at most {dev:.3g} over the hold "
                       f"window, {inside} the band of ± {run.band:g}.")
    if not run.nominal.attrs.get("converged", True):
        out.append("The optimizer stopped before its convergence test was met, so the nominal may be improvable "
                   "with more iterations.")
    return ["## Reading the results", "", " ".join(out), ""]


def markdown(run: Run, captions: dict[str, str]) -> str:
    """report.md of ``run``; ``captions`` maps each figure drawn (figures/<name>.png) to its caption."""
    lines = [f"# Separation-based stochastic control of `{run.model_label}`", ""]
    lines += _warnings_section(run) + _what_was_done(run) + _metrics(run) + _cost_parts_section(run)
    lines += _rom_section(run) + _optimizer_section(run)
    lines += _timing_section(run)
    lines += ["## Figures", ""]
    for name, caption in captions.items():
        lines += [f"![{caption}](figures/{name}.png)", "", f"*{caption}*", ""]
    lines += _reading(run)
    return "\n".join(lines)
