"""The Monte Carlo evaluation: the paper's Fig. (d) mean against the nominal, (e)-(f) the error of
one run at 0.4 L and 0.9 L with its 2 sigma bound, the applied command against the nominal and
the bounds, and the success rate, the in-band share over time and expected cost of each
controller.

Every controller name works: colours follow the order of evaluation.h5's ``controllers``,
labels its ``controller_labels``. (d) and (e)-(f) follow the first feedback controller
(:attr:`Run.feedback`), (e)-(f) against the open loop when it was run.

A model that is not 1-D has no single position axis: (d) is left out (its field maps,
:mod:`.fig_fields`, show the mean), and so are (e)-(f), whose fractions of a domain mean nothing
on a plate or a mesh; instead the error is shown at the worst point, the state where the feedback
controller's Monte Carlo mean plus two standard deviations strays furthest from the target over
the hold window (:func:`~.fig_fields.worst_deviation`).
"""

from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np

from .canvas import new_figure, new_grid, stride
from .fig_fields import worst_deviation
from .load import OPEN_LOOP, Run

__all__ = ["mean_vs_nominal", "error_at", "error_at_worst", "applied_control", "in_band_over_time",
           "in_band_fraction", "error_state", "ERROR_FRACTIONS", "MAX_INPUTS"]

# Inputs drawn by applied_control (the first ones): one panel each.
MAX_INPUTS = 12

# Positions of the paper's Fig. (e)-(f), as fractions of the domain.
ERROR_FRACTIONS = (0.4, 0.9)
# Points per profile line: more than the figure's pixels only cost memory.
MAX_POSITIONS = 2000


def mean_vs_nominal(run: Run):
    name = run.feedback
    if name is None or run.dims != 1:
        return None
    s = stride(run.n_x, MAX_POSITIONS)
    mean = np.asarray(run.group(name)["state_mean"], float)
    x_nom = np.asarray(run.nominal["x"], float)
    coords, target = run.coords[::s], run.target[::s]
    steps = run.snapshots()
    fig, axes = new_figure(4.2 * len(steps) + 0.6, 4.0, ncols=len(steps), sharey=True, squeeze=False)
    for ax, k in zip(axes[0], steps):
        if run.band is not None:
            ax.fill_between(coords, target - run.band, target + run.band, color="0.85",
                            label=f"target ± {run.band:g}")
        else:
            ax.plot(coords, target, ":", color="0.5", label="target")
        ax.plot(coords, x_nom[k, ::s], "-", color="k", lw=1.5, label="nominal")
        ax.plot(coords, mean[k, ::s], "o", ms=3.5, color=run.color(name),
                label=f"{run.label(name)}, mean of {run.runs}")
        ax.set(xlabel=run.axis_label("position"), title=f"t = {run.time[k]:g} s")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel(run.value_label())
    axes[0][0].legend(fontsize=8)
    fig.suptitle("(d) Monte Carlo mean vs nominal", fontsize=10)
    at = " and ".join(f"{run.time[k]:g} s" for k in steps)
    return fig, (f"Mean field over {run.runs} Monte Carlo runs of the {run.label(name)} controller against the "
                 f"noise-free nominal at t = {at}" + (", with the target band shaded." if run.band else "."))


def _domain(values: np.ndarray) -> tuple[float, float]:
    """The extent along one axis that the fractions of Fig. (e)-(f) refer to.

    ``values`` are the distinct coordinates along the axis, sorted. A uniform grid of n points
    with spacing d is taken to span n d (heat1d: the node at x = L is the Dirichlet boundary and
    not a state, so 0.9 L is node 0.9 n); otherwise the extent of the coordinates.
    """
    if values.size > 1:
        d = np.diff(values)
        if np.allclose(d, d[0], rtol=1e-6) and d[0] > 0:
            return float(values[0]), float(values[-1] + d[0])
        return float(values[0]), float(values[-1])
    return float(values[0]), float(values[0]) + 1.0


def error_state(coords: np.ndarray, fraction: float) -> int:
    """Index of the state nearest ``fraction`` of the domain along every axis (see :func:`_domain`).

    Parameters
    ----------
    coords : (n_x,) or (n_x, d) array of state positions
    fraction : float in [0, 1]
    """
    pts = np.asarray(coords, float)
    pts = pts[:, None] if pts.ndim == 1 else pts
    point = np.array([lo + fraction * (hi - lo) for lo, hi in (_domain(np.unique(col)) for col in pts.T)])
    return int(np.argmin(((pts - point) ** 2).sum(axis=1)))


def _shown_for_errors(run: Run) -> list[str]:
    return [c for c in dict.fromkeys((run.feedback, OPEN_LOOP)) if c in run.controllers]


def _error_figure(run: Run, i: int, title: str):
    """The error x - x_nominal of state ``i`` over time: one run and the mean ± 2σ, per controller."""
    shown = _shown_for_errors(run)
    fig, ax = new_figure(6.4, 4.0)
    t = run.time
    for name in shown:
        g = run.group(name)
        color, label = run.color(name), run.label(name)
        centre = np.asarray(g["error_mean"][:, i], float)
        sig2 = 2.0 * np.asarray(g["error_std"][:, i], float)
        if name != OPEN_LOOP:
            ax.fill_between(t, centre - sig2, centre + sig2, color=color, alpha=0.2, lw=0,
                            label=f"{label}: mean ± 2σ")
        else:
            ax.plot(t, centre - sig2, "--", color=color, lw=1)
            ax.plot(t, centre + sig2, "--", color=color, lw=1, label=f"{label}: mean ± 2σ")
        ax.plot(t, np.asarray(g["first_run_error"][:, i], float), "-", color=color, lw=1.3,
                label=f"{label}: one run")
    ax.axhline(0, color="0.5", lw=0.6)
    if run.hold_start is not None:
        ax.axvline(run.hold_start, color="0.5", ls=":", lw=1)
    lo, hi = ax.get_ylim()
    ax.set_ylim(lo, hi + 0.3 * (hi - lo))     # headroom for the legend above the curves
    ax.set(xlabel="time [s]", ylabel=run.error_label, title=title)
    ax.title.set_fontsize(10)
    ax.legend(fontsize=7, ncols=2, loc="upper center", framealpha=0.8)
    ax.grid(alpha=0.3)
    return fig, " and ".join(run.label(c) for c in shown)


def error_at(fraction: float, tag: str) -> Callable[[Run], Any]:
    """The builder of Fig. (``tag``): the error at ``fraction`` of the domain (1-D models)."""
    def build(run: Run):
        if run.dims != 1 or not _shown_for_errors(run):
            return None
        i = error_state(run.coords, fraction)
        fig, names = _error_figure(
            run, i, f"({tag}) Error x - x_nominal at {fraction:g} of the domain ({run.position(i)})")
        return fig, (f"Deviation from the nominal at {run.position(i)} (≈ {fraction:g} of the domain) in one run, "
                     f"same noise for {names}, with the Monte Carlo mean ± 2σ of each.")
    return build


def error_at_worst(run: Run):
    """A model that is not 1-D: the error at the state where the feedback strays furthest."""
    if run.dims == 1 or run.feedback is None or not _shown_for_errors(run):
        return None
    worst = worst_deviation(run, run.feedback)
    i = int(np.argmax(worst))
    fig, names = _error_figure(run, i, f"Error x - x_nominal at the worst point ({run.position(i)})")
    return fig, (f"Deviation from the nominal at {run.position(i)}, the point where the {run.label(run.feedback)} "
                 f"runs' mean + 2σ strays furthest from the target ({worst[i]:.3g}"
                 f"{(' ' + run.state_unit) if run.state_unit else ''}), in one run, same noise for {names}, with "
                 "the Monte Carlo mean ± 2σ of each.")


def applied_control(run: Run):
    """The applied command (after clipping) of each controller with feedback: mean ± std over the
    runs against the nominal and the bounds, one panel per input."""
    shown = [c for c in run.controllers if c != OPEN_LOOP and run.group(c) is not None
             and "control_mean" in run.group(c)]
    if not shown:
        return None
    u_nom = np.asarray(run.nominal["u"], float)
    n = min(run.n_u, MAX_INPUTS)
    t = run.time[: u_nom.shape[0] + 1]
    fig, axes = new_grid(n, 3, 4.0, 2.6, sharex=True)
    for j, ax in enumerate(axes):
        for n_c, c in enumerate(shown):
            g = run.group(c)
            mean = np.asarray(g["control_mean"][:, j], float)
            std = np.asarray(g["control_std"][:, j], float)
            color = run.color(c)
            # thinner line after line, so curves that coincide all stay visible
            ax.stairs(mean, t, color=color, lw=max(2.4 - 0.6 * n_c, 0.6), baseline=None,
                      label=f"{run.label(c)}: mean")
            if c == run.feedback:
                ax.stairs(mean + std, t, baseline=mean - std, fill=True, color=color, alpha=0.25, lw=0,
                          label=f"{run.label(c)}: ± std")
        ax.stairs(u_nom[:, j], t, color="k", lw=1.0, ls="--", baseline=None, label="nominal", zorder=5)
        for bound, name in ((run.u_lower, "lower"), (run.u_upper, "upper")):
            if bound is not None and np.isfinite(bound[j]):
                ax.axhline(bound[j], color="r", ls="--", lw=1, label=f"{name} bound")
        if run.hold_start is not None:
            ax.axvline(run.hold_start, color="0.5", ls=":", lw=1)
        ax.set_title(run.input_names[j], fontsize=9)
        ax.grid(alpha=0.3)
    for ax in axes[-min(3, n):]:
        ax.set_xlabel("time [s]")
    for ax in axes[::3]:
        ax.set_ylabel(f"{run.input_name} u")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=7, loc="outside lower center", ncols=min(len(labels), 4))
    fig.suptitle("Applied command: Monte Carlo mean ± std against the nominal", fontsize=10)
    more = f" (the first {n} of {run.n_u} inputs)" if n < run.n_u else ""
    bounds = " and the task's control bounds (dashed)" if (run.u_lower is not None or run.u_upper is not None) else ""
    return fig, (f"The command applied to the simulator{more}, after any clipping, averaged over {run.runs} runs "
                 f"(± one standard deviation for {run.label(run.feedback) if run.feedback in shown else run.label(shown[0])}), "
                 f"against the nominal control{bounds}.")


def in_band_over_time(run: Run):
    """The share of runs whose whole state is within the band, at every step."""
    if run.band is None:
        return None
    shown = [c for c in run.controllers if run.group(c) is not None and "in_band_share" in run.group(c)]
    if not shown:
        return None
    fig, ax = new_figure(6.4, 3.8)
    for n_c, c in enumerate(shown):
        share = 100.0 * np.asarray(run.group(c)["in_band_share"], float)
        # thinner line after line, so curves that coincide all stay visible
        ax.plot(run.time[: share.size], share, color=run.color(c), lw=max(2.8 - 0.6 * n_c, 0.8), label=run.label(c))
    if run.hold_start is not None:
        ax.axvline(run.hold_start, color="0.5", ls=":", lw=1, label=f"hold starts ({run.hold_start:g} s)")
    ax.set(xlabel="time [s]", ylabel="runs in band [%]", ylim=(-2, 105),
           title=f"Share of runs with {run.band_subject} within target ± {run.band:g}")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return fig, (f"At each time, the share of the {run.runs} Monte Carlo runs with {run.band_subject} within the band "
                 f"(target ± {run.band:g}); a run meets the task when it stays there over the whole hold window.")


def in_band_fraction(run: Run):
    names = run.controllers
    if not names:
        return None
    metrics = run.summary["controllers"]
    fractions = [metrics[c].get("in_band_fraction") for c in names]
    with_band = run.band is not None and any(f is not None for f in fractions)
    fig, axes = new_figure(9.0 if with_band else 5.0, 3.8, ncols=2 if with_band else 1, squeeze=False)
    axes = list(axes[0])
    x = np.arange(len(names))
    colors = [run.color(c) for c in names]
    ticks = [run.label(c).replace(" (", "\n(") for c in names]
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
    first = f"Share of Monte Carlo runs that kept {run.band_subject} in the band (left) and expected" if with_band \
        else "Expected"
    return fig, f"{first} cost of each controller with its standard error (cost std / sqrt(runs))."
