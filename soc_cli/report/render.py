"""Figures and the markdown report of a finished run (``figures/*.png``, ``report.md``).

Everything is read back from the run directory (nominal.h5, rom.h5, gains.h5, evaluation.h5,
summary.json), so a report can be re-rendered at any time without recomputing a stage. The
figures reproduce the paper's Fig. "Performance of the Proposed Approach" (Sec. IV: (a) the
nominal belief, (b) the optimal open-loop control, (c) identified vs experimental Markov
parameters, (d) the Monte Carlo mean against the nominal, (e)-(f) the error of one run at
0.4 L and 0.9 L with its 2 sigma bound) and add two: the Hankel singular values with the ROM
order, and the success rate and expected cost of each controller.

Matplotlib is used through ``Figure`` + ``FigureCanvasAgg`` only (no pyplot, no global state);
every file is written to a temporary name and renamed, as the artifacts are.
"""

from __future__ import annotations

import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import yaml
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from ..artifacts import Artifact, clean_temporaries, read_artifact, write_bytes_atomic, write_text_atomic
from ..errors import ArtifactError
from ..numerics.tvera import rom_markov

__all__ = ["render_report", "FIGURES"]

DPI = 110
LABELS = {"closed_loop": "ROM-LQG (closed loop)", "open_loop": "open loop", "oracle": "full-order LQG (oracle)"}
COLORS = {"closed_loop": "C0", "open_loop": "C1", "oracle": "C2"}
STAGES = ("optimize", "identify", "design", "evaluate")
# What the state and the inputs of a built-in model are, for axis labels; anything else is
# labelled generically ("state", "input").
_QUANTITY = {"heat1d": ("temperature", "°F", "heater input")}
# Positions of the paper's Fig. (e)-(f), as fractions of the domain.
ERROR_FRACTIONS = (0.4, 0.9)


@dataclass
class _Run:
    """Everything a figure or the report needs, read from the run directory."""

    run_dir: Path
    nominal: Artifact
    rom: Artifact
    gains: Artifact
    evaluation: Artifact
    summary: dict[str, Any]
    config: dict[str, Any]
    controllers: list[str]
    time: np.ndarray          # (N+1,) [s]
    coords: np.ndarray        # (n_x,)
    coords_unit: str
    target: np.ndarray        # (n_x,)
    band: float | None
    hold_start: float | None
    dt: float
    input_names: list[str]
    output_names: list[str]
    model_label: str
    runs: int
    n_x: int = field(init=False)
    n_u: int = field(init=False)
    n_y: int = field(init=False)
    N: int = field(init=False)

    def __post_init__(self) -> None:
        u = np.asarray(self.nominal["u"])
        self.N, self.n_u = u.shape
        self.n_x = np.asarray(self.nominal["x"]).shape[1]
        self.n_y = np.asarray(self.nominal["y"]).shape[1]

    def group(self, name: str) -> dict[str, np.ndarray] | None:
        g = self.evaluation.data.get(name)
        return g if isinstance(g, dict) else None

    @property
    def quantity(self) -> tuple[str, str, str]:
        return _QUANTITY.get(self.model_label, ("state", "", "input"))

    def value_label(self, prefix: str = "") -> str:
        name, unit, _ = self.quantity
        text = f"{prefix}{name}" if prefix else name
        return f"{text} [{unit}]" if unit else text

    @property
    def error_label(self) -> str:
        name, unit, _ = self.quantity
        return f"{name} error [{unit}]" if unit else f"{name} error x - x_nominal"

    @property
    def position_label(self) -> str:
        return "position [m]" if self.coords_unit == "m" else "state index"

    def position(self, i: int) -> str:
        return f"x = {self.coords[i]:.3g} m" if self.coords_unit == "m" else f"state {i}"


def _finite_or_none(value: Any) -> float | None:
    try:
        value = float(value)
    except (TypeError, ValueError):
        return None
    return value if math.isfinite(value) else None


def _json_list(value: Any) -> list[str] | None:
    try:
        out = json.loads(value) if isinstance(value, str) else value
    except (TypeError, ValueError):
        return None
    return [str(v) for v in out] if isinstance(out, list) else None


def _names(value: Any, n: int, stem: str) -> list[str]:
    names = _json_list(value)
    return names if names is not None and len(names) == n else [f"{stem}{i}" for i in range(n)]


def _load(run_dir: Path) -> _Run:
    arts = {kind: read_artifact(run_dir / f"{kind}.h5", kind) for kind in ("nominal", "rom", "gains", "evaluation")}
    ev = arts["evaluation"]
    a = ev.attrs
    path = run_dir / "summary.json"
    if path.is_file():
        try:
            summary = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ArtifactError(f"{path}: not valid JSON ({err}); rerun `soc evaluate`") from None
    elif isinstance(a.get("summary_json"), str):
        summary = json.loads(a["summary_json"])   # the copy evaluation.h5 carries
    else:
        raise ArtifactError(f"{path}: not found; run `soc evaluate` first")
    if not isinstance(summary.get("controllers"), dict):
        raise ArtifactError(f"{path}: has no 'controllers' mapping; rerun `soc evaluate`")
    try:
        config = yaml.safe_load(a["config_yaml"]) or {}
    except yaml.YAMLError:
        config = {}
    groups = [name for name, value in ev.data.items() if isinstance(value, dict)]
    listed = _json_list(a.get("controllers")) or groups
    controllers = [c for c in listed if c in groups and c in summary["controllers"]]
    for name in ("time", "coords", "target"):
        if name not in ev.data:
            raise ArtifactError(f"{ev.path}: dataset {name!r} is missing; rerun `soc evaluate`")
    n_u = np.asarray(arts["nominal"]["u"]).shape[1]
    n_y = np.asarray(arts["nominal"]["y"]).shape[1]
    band = _finite_or_none(a.get("band"))
    return _Run(
        run_dir=run_dir, nominal=arts["nominal"], rom=arts["rom"], gains=arts["gains"], evaluation=ev,
        summary=summary, config=config if isinstance(config, dict) else {}, controllers=controllers,
        time=np.asarray(ev["time"], float), coords=np.asarray(ev["coords"], float),
        coords_unit=str(a.get("coords_unit", "index")), target=np.asarray(ev["target"], float),
        band=band if band is not None and band > 0 else None, hold_start=_finite_or_none(a.get("hold_start")),
        dt=float(a.get("dt", arts["nominal"].attrs.get("dt", 1.0))),
        input_names=_names(a.get("input_names"), n_u, "u"),
        output_names=_names(a.get("output_names"), n_y, "y"),
        model_label=str(a.get("model_label", "model")), runs=int(a.get("runs", summary.get("runs", 0))),
    )


# ---------------------------------------------------------------------------------------------
# Figures: each builder returns (Figure, caption) or None when the run lacks what it shows.

def _figure(width: float, height: float, ncols: int = 1, **kw) -> tuple[Figure, Any]:
    fig = Figure(figsize=(width, height), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, ncols, **kw)
    return fig, axes


def _nominal_belief(run: _Run):
    mean = np.asarray(run.nominal["belief_mean"], float)
    fig, ax = _figure(6.4, 4.6)
    mesh = ax.pcolormesh(run.coords, run.time, mean, shading="nearest", cmap="inferno")
    fig.colorbar(mesh, ax=ax, label=run.value_label("belief mean "))
    if run.hold_start is not None:
        ax.axhline(run.hold_start, color="w", ls="--", lw=1, label=f"hold starts ({run.hold_start:g} s)")
        ax.legend(loc="lower right", fontsize=8)
    ax.set(xlabel=run.position_label, ylabel="time [s]", title="(a) Open-loop nominal belief mean")
    return fig, (f"Nominal belief mean (EnKF over the optimized open-loop control) of {run.value_label()} "
                 f"over position and time.")


def _nominal_control(run: _Run):
    u = np.asarray(run.nominal["u"], float)
    fig, ax = _figure(6.4, 4.0)
    t = run.time[: u.shape[0] + 1]
    for i in range(u.shape[1]):
        # u_k holds over [t_k, t_{k+1}): a step plot shows what the simulator received.
        ax.stairs(u[:, i], t, label=run.input_names[i], lw=1.4, baseline=None)
    if run.hold_start is not None:
        ax.axvline(run.hold_start, color="0.5", ls="--", lw=1)
    unit = run.quantity[2]
    ax.set(xlabel="time [s]", ylabel=f"{unit} u [-]" if unit != "input" else "input u",
           title="(b) Optimal open-loop control")
    ax.legend(fontsize=8, ncols=2 if u.shape[1] > 4 else 1)
    ax.grid(alpha=0.3)
    return fig, f"The optimized open-loop control, one line per input ({run.nominal.attrs.get('method', '?')} optimizer)."


def _markov_channel(run: _Run) -> tuple[int, int]:
    if run.n_y == run.n_u:
        return run.n_u // 2, run.n_u // 2
    return run.n_y // 2, run.n_u // 2


def _markov_comparison(run: _Run):
    h_exp = np.asarray(run.rom["markov"], float)
    h_rom = rom_markov(run.rom["A"], run.rom["B"], run.rom["C"])
    N = h_exp.shape[1]
    i, m = _markov_channel(run)
    j = np.arange(N)
    exp, rom = h_exp[N, :, i, m], h_rom[N, :, i, m]
    norm = np.linalg.norm(exp)
    channel_err = np.linalg.norm(rom - exp) / norm if norm > 0 else float("nan")
    total_err = float(run.rom.attrs.get("markov_rel_error", float("nan")))
    fig, ax = _figure(6.4, 4.0)
    ax.plot(j, exp, "o", ms=4, mfc="none", color="C3", label="experiment (impulse responses)")
    ax.plot(j, rom, "-", color="C0", lw=1.4, label=f"identified ROM (order {int(np.asarray(run.rom['order'])[N])})")
    ax.axhline(0, color="0.7", lw=0.6)
    ax.set(xlabel="impulse time step j", ylabel=f"h[N={N}, j]  ({run.output_names[i]} / {run.input_names[m]})",
           title=f"(c) Markov parameters at k = N: rel. error {channel_err:.2e} (channel), {total_err:.2e} (all)")
    ax.title.set_fontsize(9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return fig, (f"Markov parameters h_(N,j) of the channel {run.input_names[m]} -> {run.output_names[i]} at the "
                 f"last time step: impulse experiments (markers) against the identified ROM (line); "
                 f"relative error {channel_err:.2e} on this channel, {total_err:.2e} over all k, j and channels.")


def _snapshot_times(run: _Run) -> list[float]:
    end = float(run.time[-1])
    first = run.hold_start if run.hold_start is not None else float(run.time[len(run.time) // 2])
    return [first, end] if first < end else [end]


def _mean_vs_nominal(run: _Run):
    name = "closed_loop" if "closed_loop" in run.controllers else (run.controllers[0] if run.controllers else None)
    if name is None:
        return None
    mean = np.asarray(run.group(name)["state_mean"], float)
    x_nom = np.asarray(run.nominal["x"], float)
    times = _snapshot_times(run)
    fig, axes = _figure(4.2 * len(times) + 0.6, 4.0, ncols=len(times), sharey=True, squeeze=False)
    for ax, t in zip(axes[0], times):
        k = int(np.argmin(np.abs(run.time - t)))
        if run.band is not None:
            ax.fill_between(run.coords, run.target - run.band, run.target + run.band, color="0.85",
                            label=f"target ± {run.band:g}")
        else:
            ax.plot(run.coords, run.target, ":", color="0.5", label="target")
        ax.plot(run.coords, x_nom[k], "-", color="k", lw=1.5, label="nominal")
        ax.plot(run.coords, mean[k], "o", ms=3.5, color=COLORS.get(name, "C0"),
                label=f"{LABELS.get(name, name)}, mean of {run.runs}")
        ax.set(xlabel=run.position_label, title=f"t = {run.time[k]:g} s")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel(run.value_label())
    axes[0][0].legend(fontsize=8)
    fig.suptitle("(d) Monte Carlo mean vs nominal", fontsize=10)
    at = " and ".join(f"{t:g} s" for t in times)
    return fig, (f"Mean field over {run.runs} Monte Carlo runs of the {LABELS.get(name, name)} controller against the "
                 f"noise-free nominal at t = {at}" + (", with the target band shaded." if run.band else "."))


def _domain(coords: np.ndarray) -> tuple[float, float]:
    """The extent that the fractions of Fig. (e)-(f) refer to.

    A uniform grid of n points with spacing d is taken to span n d (heat1d: the node at x = L
    is the Dirichlet boundary and not a state, so 0.9 L is node 0.9 n); otherwise the extent of
    the coordinates.
    """
    if coords.size > 1:
        d = np.diff(coords)
        if np.allclose(d, d[0], rtol=1e-6) and d[0] > 0:
            return float(coords[0]), float(coords[-1] + d[0])
        return float(coords.min()), float(coords.max())
    return float(coords[0]), float(coords[0]) + 1.0


def error_state(coords: np.ndarray, fraction: float) -> int:
    """Index of the state nearest ``fraction`` of the domain (see :func:`_domain`)."""
    lo, hi = _domain(np.asarray(coords, float))
    return int(np.argmin(np.abs(np.asarray(coords, float) - (lo + fraction * (hi - lo)))))


def _error_at(fraction: float) -> Callable[[_Run], Any]:
    def build(run: _Run):
        shown = [c for c in ("closed_loop", "open_loop") if c in run.controllers]
        if not shown:
            return None
        i = error_state(run.coords, fraction)
        fig, ax = _figure(6.4, 4.0)
        t = run.time
        for name in shown:
            g = run.group(name)
            color, label = COLORS[name], LABELS[name]
            centre = np.asarray(g["error_mean"], float)[:, i]
            sig2 = 2.0 * np.asarray(g["error_std"], float)[:, i]
            if name == "closed_loop":
                ax.fill_between(t, centre - sig2, centre + sig2, color=color, alpha=0.2, lw=0,
                                label=f"{label}: mean ± 2σ")
            else:
                ax.plot(t, centre - sig2, "--", color=color, lw=1)
                ax.plot(t, centre + sig2, "--", color=color, lw=1, label=f"{label}: mean ± 2σ")
            ax.plot(t, np.asarray(g["first_run_error"], float)[:, i], "-", color=color, lw=1.3,
                    label=f"{label}: one run")
        ax.axhline(0, color="0.5", lw=0.6)
        if run.hold_start is not None:
            ax.axvline(run.hold_start, color="0.5", ls=":", lw=1)
        lo, hi = ax.get_ylim()
        ax.set_ylim(lo, hi + 0.3 * (hi - lo))     # headroom for the legend above the curves
        tag = "e" if fraction == ERROR_FRACTIONS[0] else "f"
        ax.set(xlabel="time [s]", ylabel=run.error_label,
               title=f"({tag}) Error x - x_nominal at {fraction:g} of the domain ({run.position(i)})")
        ax.title.set_fontsize(10)
        ax.legend(fontsize=7, ncols=2, loc="upper center", framealpha=0.8)
        ax.grid(alpha=0.3)
        names = " and ".join(LABELS[c] for c in shown)
        return fig, (f"Deviation from the nominal at {run.position(i)} (≈ {fraction:g} of the domain) in one run, "
                     f"same noise for {names}, with the Monte Carlo mean ± 2σ of each.")
    return build


def _hankel_singular_values(run: _Run):
    s = np.asarray(run.rom["singular_values"], float)
    order = np.asarray(run.rom["order"], int)
    rank_tol = _finite_or_none(run.rom.attrs.get("rank_tol"))
    floor = _finite_or_none(run.rom.attrs.get("roundoff_floor")) or 0.0
    live = np.flatnonzero(s[:, 0] > 0)
    fig, (ax, ax2) = _figure(10.0, 4.0, ncols=2)
    if live.size:
        picks = live[np.unique(np.linspace(0, live.size - 1, min(4, live.size)).round().astype(int))]
        for n, k in enumerate(picks):
            norm = s[k] / s[k, 0]
            keep = norm > 0
            color = f"C{n}"
            ax.semilogy(np.flatnonzero(keep) + 1, norm[keep], ".-", color=color, lw=1,
                        label=f"k = {k} (t = {run.time[k]:g} s), order {order[k]}")
            threshold = max(rank_tol or 0.0, floor / s[k, 0])
            if threshold > 0:
                ax.axhline(threshold, color=color, ls=":", lw=1)
        if rank_tol is not None:
            ax.axhline(rank_tol, color="k", ls="--", lw=1, label=f"rank_tol = {rank_tol:g}")
    ax.set(xlabel="singular value index i", ylabel="σ_i / σ_1",
           title="Normalized Hankel singular values (dotted: threshold)")
    ax.title.set_fontsize(10)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3, which="both")
    ax2.step(run.time[: order.size], order, where="post", color="C0")
    ax2.set(xlabel="time [s]", ylabel="ROM order r_k", title=f"ROM order over time (max {order.max()})")
    ax2.set_ylim(bottom=0)
    ax2.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax2.grid(alpha=0.3)
    cut = f"rank_tol = {rank_tol:g}" if rank_tol is not None else "the rank tolerance"
    return fig, (f"Left: Hankel singular values at a few time steps, normalized by the largest, with the order "
                 f"selection threshold at that k (dotted: the larger of {cut} and the round-off floor "
                 f"{floor:.2g} divided by σ_1). "
                 f"Right: the ROM order in force at each time.")


def _in_band_fraction(run: _Run):
    names = run.controllers
    if not names:
        return None
    metrics = run.summary["controllers"]
    fractions = [metrics[c].get("in_band_fraction") for c in names]
    with_band = run.band is not None and any(f is not None for f in fractions)
    fig, axes = _figure(9.0 if with_band else 5.0, 3.8, ncols=2 if with_band else 1, squeeze=False)
    axes = list(axes[0])
    x = np.arange(len(names))
    colors = [COLORS.get(c, "C7") for c in names]
    ticks = [LABELS.get(c, c).replace(" (", "\n(") for c in names]
    if with_band:
        ax = axes.pop(0)
        pct = [100.0 * f if f is not None else 0.0 for f in fractions]
        bars = ax.bar(x, pct, color=colors)
        ax.bar_label(bars, labels=[f"{p:.1f}%" if f is not None else "n/a" for p, f in zip(pct, fractions)],
                     fontsize=8)
        ax.set(ylabel="runs in band [%]", ylim=(0, 110), title=f"Share of runs within target ± {run.band:g}")
        ax.set_xticks(x, ticks, fontsize=8)
    ax = axes[0]
    cost = np.array([metrics[c]["expected_cost"] for c in names], float)
    se = np.array([metrics[c]["cost_std"] for c in names], float) / math.sqrt(max(run.runs, 1))
    ax.bar(x, cost, yerr=se, capsize=4, color=colors)
    ax.set(ylabel="expected cost", title=f"Expected cost ± standard error ({run.runs} runs)")
    ax.set_xticks(x, ticks, fontsize=8)
    for a in fig.axes:
        a.grid(alpha=0.3, axis="y")
    first = "Share of Monte Carlo runs that kept the whole field in the band (left) and expected" if with_band \
        else "Expected"
    return fig, f"{first} cost of each controller with its standard error (cost std / sqrt(runs))."


FIGURES: dict[str, Callable[[_Run], Any]] = {
    "nominal_belief": _nominal_belief,
    "nominal_control": _nominal_control,
    "markov_comparison": _markov_comparison,
    "mean_vs_nominal": _mean_vs_nominal,
    "error_at_0.4L": _error_at(ERROR_FRACTIONS[0]),
    "error_at_0.9L": _error_at(ERROR_FRACTIONS[1]),
    "hankel_singular_values": _hankel_singular_values,
    "in_band_fraction": _in_band_fraction,
}


def _save(fig: Figure, path: Path) -> Path:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=DPI)
    return write_bytes_atomic(path, buffer.getvalue())


# ---------------------------------------------------------------------------------------------
# The markdown report.

def _g(value: Any, digits: int = 4) -> str:
    v = _finite_or_none(value)
    return "n/a" if v is None else f"{v:.{digits}g}"


def _pct(value: Any) -> str:
    v = _finite_or_none(value)
    return "n/a" if v is None else f"{100.0 * v:.1f}%"


def _matrix_text(spec: Any, n: int, symbol: str) -> str:
    if spec is None:
        return f"{symbol} = 0"
    if isinstance(spec, (int, float)):
        return f"{symbol} = {spec:g}·I_{n}"
    arr = np.asarray(spec, float)
    if arr.ndim == 1:
        shown = ", ".join(f"{v:g}" for v in arr[:6]) + (", ..." if arr.size > 6 else "")
        return f"{symbol} = diag({shown})"
    return f"{symbol} = a full {arr.shape[0]}x{arr.shape[1]} matrix (trace {np.trace(arr):g})"


def _steps(value: Any) -> str:
    v = _finite_or_none(value)
    return "—" if v is None else f"{int(v):,}"


def _what_was_done(run: _Run) -> list[str]:
    noise = run.config.get("noise", {}) or {}
    horizon = run.N * run.dt
    controllers = ", ".join(LABELS.get(c, c) for c in run.controllers)
    task = ""
    if run.band is not None:
        start = f"from t = {run.hold_start:g} s" if run.hold_start is not None else "over the horizon"
        target = np.unique(run.target)
        tgt = f"{target[0]:g}" if target.size == 1 else "the target"
        task = (f" The task is to bring every state to {tgt} ± {run.band:g} {run.quantity[1]}".rstrip()
                + f" and hold it there {start} to the end.")
    method = run.nominal.attrs.get("method", "?")
    return [
        "## What was done",
        "",
        f"The model `{run.model_label}` is a black-box simulator with n_x = {run.n_x} states, n_u = {run.n_u} "
        f"inputs and n_y = {run.n_y} outputs, controlled over N = {run.N} steps of dt = {run.dt:g} s "
        f"({horizon:g} s). Process noise ({_matrix_text(noise.get('process_cov'), run.n_u, 'W')}) is added to the "
        f"controls, measurement noise ({_matrix_text(noise.get('measurement_cov'), run.n_y, 'V')}) to the outputs, "
        f"and the initial state is uncertain ({_matrix_text(noise.get('initial_cov'), run.n_x, 'Σ_0')}).{task} "
        f"Each controller ({controllers}) was run {run.runs} times (seed {run.summary.get('seed', '?')}) on the "
        f"true nonlinear simulator, with the same noise for every controller.",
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
        "4. **Evaluate**: the resulting LQG feedback around the nominal is run with noise on the true simulator "
        "and compared with the open loop" + (" and a full-order LQG oracle." if "oracle" in run.controllers else "."),
        "",
    ]


def _metrics(run: _Run) -> list[str]:
    lines = ["## Results", "", "| controller | expected cost ± std | in band | rms error |", "|---|---:|---:|---:|"]
    for c in run.controllers:
        m = run.summary["controllers"][c]
        lines.append(f"| {LABELS.get(c, c)} (`{c}`) | {_g(m.get('expected_cost'))} ± {_g(m.get('cost_std'), 3)} "
                     f"| {_pct(m.get('in_band_fraction'))} | {_g(m.get('rms_error'), 3)} |")
    band = (f"the whole field within target ± {run.band:g} at every step of the hold window"
            if run.band is not None else "n/a here: the config defines no band")
    lines += [
        "",
        "- *expected cost*: the task cost (state and control terms) realized on the true state, averaged over "
        "the runs; ± its standard deviation over runs.",
        f"- *in band*: the share of runs that met the task ({band}).",
        "- *rms error*: root mean square over runs, time and states of x_k - x_nominal_k, the deviation the "
        "feedback exists to remove.",
        "",
    ]
    return lines


def _rom_section(run: _Run) -> list[str]:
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


def _optimizer_section(run: _Run) -> list[str]:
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


def _timing_section(run: _Run) -> list[str]:
    timing = run.summary.get("timing_s", {}) or {}
    steps = {"optimize": run.nominal.attrs.get("model_steps"), "identify": run.rom.attrs.get("model_steps"),
             "design": None, "evaluate": run.evaluation.attrs.get("model_steps")}
    lines = ["## Timing", "", "| stage | wall time [s] | model steps |", "|---|---:|---:|"]
    stages = list(STAGES) + [s for s in timing if s not in STAGES]
    for stage in stages:
        lines.append(f"| {stage} | {_g(timing.get(stage), 3)} | {_steps(steps.get(stage))} |")
    total_t = sum(v for v in (_finite_or_none(timing.get(s)) for s in stages) if v is not None)
    total_s = sum(int(v) for v in (_finite_or_none(steps.get(s)) for s in stages) if v is not None)
    lines += [f"| total | {total_t:.3g} | {total_s:,} |", "",
              "Model steps count black-box state steps (a batch of B states stepped once counts B).", ""]
    return lines


def _relative(a: float, b: float) -> str:
    """``a`` relative to ``b`` as a signed percentage."""
    return f"{100.0 * (a - b) / abs(b):+.1f}%" if b else "n/a"


def _paired_z(run: _Run, a: str, b: str) -> float | None:
    """Mean cost difference in paired standard errors (every controller sees the same noise)."""
    ca, cb = (np.asarray(run.group(c)["cost"], float) for c in (a, b))
    if ca.shape != cb.shape or ca.size < 2:
        return None
    d = ca - cb
    se = d.std(ddof=1) / math.sqrt(d.size)
    return float(d.mean() / se) if se > 0 else None


def _reading(run: _Run) -> list[str]:
    m = run.summary["controllers"]
    out = []
    if "closed_loop" in m and "open_loop" in m and "closed_loop" in run.controllers and "open_loop" in run.controllers:
        cl, ol = m["closed_loop"], m["open_loop"]
        z = _paired_z(run, "closed_loop", "open_loop")
        zt = f", {abs(z):.1f} paired standard errors" if z is not None else ""
        verb = "lowers" if cl["expected_cost"] < ol["expected_cost"] else "raises"
        text = (f"The ROM-based feedback {verb} the expected cost from {_g(ol['expected_cost'])} (open loop) to "
                f"{_g(cl['expected_cost'])} ({_relative(cl['expected_cost'], ol['expected_cost'])}{zt}) and its "
                f"spread over runs from {_g(ol['cost_std'], 3)} to {_g(cl['cost_std'], 3)}; the rms deviation from "
                f"the nominal goes from {_g(ol['rms_error'], 3)} to {_g(cl['rms_error'], 3)}.")
        fcl, fol = _finite_or_none(cl.get("in_band_fraction")), _finite_or_none(ol.get("in_band_fraction"))
        if fcl is not None and fol is not None:
            text += f" {_pct(fcl)} of closed-loop runs meet the task, against {_pct(fol)} in open loop."
        out.append(text)
    if "closed_loop" in m and "oracle" in m and "oracle" in run.controllers and "closed_loop" in run.controllers:
        cl, orc = m["closed_loop"], m["oracle"]
        z = _paired_z(run, "closed_loop", "oracle")
        zt = f" ({abs(z):.1f} paired standard errors)" if z is not None else ""
        rel = _relative(cl["expected_cost"], orc["expected_cost"])
        out.append(f"Against the full-order LQG oracle on the exact linearization ({_g(orc['expected_cost'])}), the "
                   f"closed-loop cost is {rel}{zt}"
                   + (": no measurable difference." if z is not None and abs(z) < 2 else
                      ("; the oracle is the best linear feedback only for the linearized dynamics and its own "
                       "quadratic weights, not for the nonlinear task cost, so it is a reference rather than a bound."
                       if cl["expected_cost"] < orc["expected_cost"] else
                       ": the price of the reduced model and of weighting the sensors instead of the whole state.")))
    order = int(np.max(run.rom["order"]))
    out.append(f"The ROM has order {order} for {run.n_x} states and reproduces the experimental Markov "
               f"parameters to a relative error of {_g(run.rom.attrs.get('markov_rel_error'), 2)}.")
    if run.band is not None and run.hold_start is not None:
        hold = run.time >= run.hold_start - 1e-9 * max(1.0, run.dt)
        dev = float(np.abs(np.asarray(run.nominal["x"], float)[hold] - run.target).max())
        inside = "inside" if dev <= run.band else "outside"
        out.append(f"The noise-free nominal deviates from the target by at most {dev:.3g} over the hold window, "
                   f"{inside} the band of ± {run.band:g}.")
    if not run.nominal.attrs.get("converged", True):
        out.append("The optimizer stopped before its convergence test was met, so the nominal may be improvable "
                   "with more iterations.")
    return ["## Reading the results", "", " ".join(out), ""]


def _markdown(run: _Run, captions: dict[str, str]) -> str:
    lines = [f"# Separation-based stochastic control of `{run.model_label}`", ""]
    lines += _what_was_done(run) + _metrics(run) + _rom_section(run) + _optimizer_section(run)
    lines += _timing_section(run)
    lines += ["## Figures", ""]
    for name, caption in captions.items():
        lines += [f"![{caption}](figures/{name}.png)", "", f"*{caption}*", ""]
    lines += _reading(run)
    return "\n".join(lines)


def render_report(run_dir: str | Path, progress=None) -> list[Path]:
    """Write ``figures/*.png`` and ``report.md`` of a finished run.

    Parameters
    ----------
    run_dir : path of a run directory holding nominal.h5, rom.h5, gains.h5, evaluation.h5 and
        summary.json (nothing is recomputed: the report can be re-rendered at any time)
    progress : soc_cli.progress.Progress or None

    Returns
    -------
    list of Path
        The files written, figures first and report.md last. A figure that the run cannot show
        (e.g. no controller to compare) is left out, and an old copy of it removed.

    Raises
    ------
    ArtifactError
        An input file is missing, corrupt or of the wrong kind.
    """
    run_dir = Path(run_dir)
    run = _load(run_dir)
    fig_dir = run_dir / "figures"
    fig_dir.mkdir(exist_ok=True)
    clean_temporaries(fig_dir)
    written: list[Path] = []
    captions: dict[str, str] = {}
    for name, build in FIGURES.items():
        path = fig_dir / f"{name}.png"
        made = build(run)
        if made is None:
            path.unlink(missing_ok=True)
            continue
        fig, caption = made
        written.append(_save(fig, path))
        captions[name] = caption
    written.append(write_text_atomic(run_dir / "report.md", _markdown(run, captions)))
    if progress is not None:
        progress.note(f"report: {len(captions)} figures -> {fig_dir}, {written[-1]}")
    return written
