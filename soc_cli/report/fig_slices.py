"""Slices through a 3-D field (``figures/slices_mean.png``, ``figures/slices_deviation.png``):
the Monte Carlo mean of the feedback controller and its deviation from the target, on the three
orthogonal mid-planes and on the three planes through the worst point.

Drawn when evaluation.h5's ``coords`` is ``(n_x, 3)`` and its ``grid_shape`` has three entries
``(planes, rows, cols)``: a state vector reshapes in C order (``i = (plane * rows + row) * cols
+ col``; columns along x, rows along y, planes along z), so ``coords[:cols, 0]``,
``coords[:rows * cols:cols, 1]`` and ``coords[::rows * cols, 2]`` are the positions along the
three axes (heat3d's layout).

The worst point is the node and time step where ``|mean - target|`` is largest over the hold
window (every step after the first without one): the step the figures show, and the point
whose three planes fill the lower row. Finding it reads the mean one time step at a time; the
figures then hold a single state-sized snapshot, and each slice is thinned to at most
:data:`MAX_PIXELS` per axis.
"""

from __future__ import annotations

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from .canvas import DPI, stride
from .load import Run

__all__ = ["slices_mean", "slices_deviation", "worst_point", "is_volume", "MAX_PIXELS"]

MAX_PIXELS = 300
_AXES = ("x", "y", "z")


def is_volume(run: Run) -> bool:
    """A 3-D model on a grid: the report draws slices through it."""
    return run.dims == 3 and len(run.grid_shape) == 3


def _positions(run: Run) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The node positions along x, y and z (the grid's columns, rows and planes)."""
    planes, rows, cols = run.grid_shape
    c = run.coords
    return c[:cols, 0], c[:rows * cols:cols, 1], c[::rows * cols, 2]


def _hold_steps(run: Run) -> np.ndarray:
    if run.hold_start is not None:
        steps = np.flatnonzero(run.time >= run.hold_start - 1e-9 * max(1.0, abs(run.hold_start)))
        if steps.size:
            return steps
    return np.arange(1, len(run.time)) if len(run.time) > 1 else np.arange(len(run.time))


def worst_point(run: Run, name: str) -> tuple[int, int, float]:
    """``(k, i, deviation)``: the time step and state where controller ``name``'s mean is farthest
    from the target over the hold window, and that signed deviation (one row read at a time)."""
    mean = run.group(name)["state_mean"]
    best = (-1.0, 0, 0, 0.0)
    for k in _hold_steps(run):
        dev = np.asarray(mean[int(k)], float) - run.target
        i = int(np.argmax(np.abs(dev)))
        if abs(dev[i]) > best[0]:
            best = (abs(dev[i]), int(k), i, float(dev[i]))
    return best[1], best[2], best[3]


def _edges(centres: np.ndarray) -> tuple[float, float]:
    half = (centres[-1] - centres[0]) / (2 * (centres.size - 1)) if centres.size > 1 else 0.5
    return float(centres[0] - half), float(centres[-1] + half)


def _slices(run: Run, volume: np.ndarray, point: tuple[int, int, int]):
    """The three planes through grid node ``point = (l, j, i)``: (image, horizontal axis,
    vertical axis, the fixed axis, its index), thinned."""
    l, j, i = point
    s = stride(max(run.grid_shape), MAX_PIXELS)
    return [
        (volume[:, :, i][::s, ::s], 1, 2, 0, i),   # x = x_i: y across, z up
        (volume[:, j, :][::s, ::s], 0, 2, 1, j),   # y = y_j: x across, z up
        (volume[l, :, :][::s, ::s], 0, 1, 2, l),   # z = z_l: x across, y up
    ]


def _figure(run: Run, name: str, values: np.ndarray, *, label: str, title: str, cmap: str,
            limits: tuple[float, float], worst: tuple[int, int, int], contours: float | None = None) -> Figure:
    pos = _positions(run)
    mid = tuple(g // 2 for g in run.grid_shape)
    volume = values.reshape(run.grid_shape)
    fig = Figure(figsize=(11.0, 7.2), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 3)
    image = None
    for row, (point, what) in enumerate(((mid, "mid-plane"), (worst, "through the worst point"))):
        for ax, (img, h, v, fixed, index) in zip(axes[row], _slices(run, volume, point)):
            extent = (*_edges(pos[h]), *_edges(pos[v]))
            image = ax.imshow(img, origin="lower", extent=extent, cmap=cmap, vmin=limits[0], vmax=limits[1],
                              aspect="equal", interpolation="nearest")
            if contours is not None and np.ptp(img) > 0:
                s = stride(max(run.grid_shape), MAX_PIXELS)
                levels = [lv for lv in (-contours, contours) if img.min() < lv < img.max()]
                if levels:
                    ax.contour(pos[h][::s], pos[v][::s], img, levels=levels, colors="k", linewidths=0.8,
                               linestyles="dashed")
            if row == 1:
                wl, wj, wi = worst
                at = (pos[0][wi], pos[1][wj], pos[2][wl])
                ax.plot(at[h], at[v], marker="x", color="cyan" if cmap == "inferno" else "k", ms=9, mew=2,
                        clip_on=False)  # a corner node stays visible
            unit = f" {run.coords_unit}" if run.coords_unit else ""
            ax.set(xlabel=run.axis_label(_AXES[h]), ylabel=run.axis_label(_AXES[v]),
                   title=f"{_AXES[fixed]} = {pos[fixed][index]:.3g}{unit} ({what})")
    fig.colorbar(image, ax=list(axes.ravel()), label=label, shrink=0.8)
    fig.suptitle(title, fontsize=10)
    return fig


def _worst_text(run: Run, k: int, i: int, dev: float) -> str:
    unit = f" {run.state_unit}" if run.state_unit else ""
    return f"worst |mean - target| {abs(dev):.3g}{unit} at {run.position(i)}, t = {run.time[k]:g} s"


def _point(run: Run, i: int) -> tuple[int, int, int]:
    return tuple(int(v) for v in np.unravel_index(i, run.grid_shape))


def slices_mean(run: Run):
    name = run.feedback
    if not is_volume(run) or name is None:
        return None
    k, i, dev = worst_point(run, name)
    mean = np.asarray(run.group(name)["state_mean"][k], float)
    lo, hi = float(mean.min()), float(mean.max())
    fig = _figure(run, name, mean, label=run.value_label("mean "), cmap="inferno",
                  limits=(lo, hi) if hi > lo else (lo - 0.5, hi + 0.5), worst=_point(run, i),
                  title=f"Monte Carlo mean, {run.label(name)}, t = {run.time[k]:g} s; {_worst_text(run, k, i, dev)}")
    return fig, (f"Mean {run.value_label()} over {run.runs} Monte Carlo runs of the {run.label(name)} controller at "
                 f"t = {run.time[k]:g} s, the time of the largest deviation from the target in the hold window, "
                 "on the three mid-planes of the cube (top) and the three planes through the worst point "
                 f"(bottom, marked x): {_worst_text(run, k, i, dev)}.")


def slices_deviation(run: Run):
    name = run.feedback
    if not is_volume(run) or name is None:
        return None
    k, i, dev = worst_point(run, name)
    values = np.asarray(run.group(name)["state_mean"][k], float) - run.target
    bound = max(abs(dev), run.band or 0.0) or 1.0
    band = f"; dashed where it reaches the band ±{run.band:g}" if run.band else ""
    fig = _figure(run, name, values, label=f"mean - target [{run.state_unit}]" if run.state_unit else "mean - target",
                  cmap="RdBu_r", limits=(-bound, bound), worst=_point(run, i), contours=run.band,
                  title=f"Deviation of the Monte Carlo mean from the target, {run.label(name)}, t = {run.time[k]:g} s{band}")
    return fig, (f"Mean minus target of {run.value_label()} over {run.runs} Monte Carlo runs of the {run.label(name)} "
                 f"controller at t = {run.time[k]:g} s on the mid-planes (top) and the planes through the worst "
                 f"point (bottom, marked x), on a colour scale symmetric about zero{band}: "
                 f"{_worst_text(run, k, i, dev)}.")
