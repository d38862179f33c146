"""Field maps of a 2-D model (``figures/field_*.png``): the nominal state, the Monte Carlo mean and
its spread at t = 0, the hold start (mid-horizon without one) and the end, and the worst deviation
from the target over the hold window.

Drawn when evaluation.h5's ``coords`` is ``(n_x, 2)``. With a two-entry ``grid_shape``
``(rows, cols)`` a state vector reshapes in C order (``i = row * cols + col``, rows along y,
columns along x), so ``coords[:cols, 0]`` are the column positions and ``coords[::cols, 1]`` the
row positions, and a map is an image. Without one the nodes are scattered (an unstructured
mesh): a map is drawn on the Delaunay triangulation of the nodes (``matplotlib.tri``), with
the triangles much longer than the mesh's typical edge (across a hole or a concave boundary)
left out. A 1-D model has no such figures.

Only the few snapshots shown are read, each one time step, and a map is thinned to at most
:data:`MAX_PIXELS` per axis (:data:`MAX_NODES` scattered nodes) before drawing: a 1000 x 1000
plate costs a few state-sized rows, never ``n_x x n_x`` or ``(N+1) x n_x`` copies.
"""

from __future__ import annotations

import numpy as np
from matplotlib.tri import Triangulation

from .canvas import new_figure, stride
from .load import Run

__all__ = ["field_nominal", "field_mean", "field_std", "field_worst_deviation", "worst_deviation", "MAX_PIXELS",
           "MAX_NODES"]

# Per axis of a drawn map: about the panel's pixels at the report's DPI.
MAX_PIXELS = 400
# Scattered nodes drawn at most (every s-th node beyond it): a triangulation of more shows nothing more.
MAX_NODES = 40000
# A triangle with an edge longer than this many times the median edge spans a hole or a concave
# boundary of the mesh, not the field: it is left out of the map.
LONG_EDGE = 4.0


def _edges(centres: np.ndarray) -> tuple[float, float]:
    """Outer edges of cells centred on ``centres`` (evenly spaced, ascending or descending)."""
    half = (centres[-1] - centres[0]) / (2 * (centres.size - 1)) if centres.size > 1 else 0.5
    return float(centres[0] - half), float(centres[-1] + half)


def _extent(run: Run) -> tuple[float, float, float, float]:
    """(left, right, bottom, top) of the maps: for ``imshow(origin="lower")`` on a grid (row 0 at
    ``coords[0, 1]``), the nodes' bounding box when scattered."""
    if not run.is_grid:
        xy = run.coords
        return float(xy[:, 0].min()), float(xy[:, 0].max()), float(xy[:, 1].min()), float(xy[:, 1].max())
    cols = run.grid_shape[1]
    return (*_edges(run.coords[:cols, 0]), *_edges(run.coords[::cols, 1]))


def _nodes(run: Run) -> np.ndarray:
    """The scattered nodes drawn (every s-th, at most :data:`MAX_NODES`)."""
    return np.arange(0, run.n_x, stride(run.n_x, MAX_NODES))


def triangulation(run: Run) -> Triangulation:
    """The Delaunay triangulation of the drawn scattered nodes, long triangles masked (cached)."""
    cache = run.__dict__.setdefault("_cache", {})
    if "tri" not in cache:
        xy = run.coords[_nodes(run)]
        tri = Triangulation(xy[:, 0], xy[:, 1])
        t = tri.triangles
        edges = np.stack([np.hypot(*(xy[t[:, a]] - xy[t[:, b]]).T) for a, b in ((0, 1), (1, 2), (2, 0))], axis=1)
        longest = edges.max(axis=1)
        tri.set_mask(longest > LONG_EDGE * np.median(edges))
        cache["tri"] = tri
    return cache["tri"]


def _image(run: Run, state: np.ndarray) -> np.ndarray:
    """``state`` (n_x,) as drawn: a (rows, cols) map thinned for drawing (a strided view) on a
    grid, the drawn nodes' values when scattered."""
    if not run.is_grid:
        return np.asarray(state, float)[_nodes(run)]
    s = stride(max(run.grid_shape), MAX_PIXELS)
    return np.asarray(state, float).reshape(run.grid_shape)[::s, ::s]


def _draw(ax, run: Run, img: np.ndarray, cmap: str, limits: tuple[float, float], aspect: str):
    if run.is_grid:
        return ax.imshow(img, origin="lower", extent=_extent(run), cmap=cmap, vmin=limits[0], vmax=limits[1],
                         aspect=aspect, interpolation="nearest")
    art = ax.tripcolor(triangulation(run), img, shading="gouraud", cmap=cmap, vmin=limits[0], vmax=limits[1])
    ax.set_aspect(aspect)
    return art


def _maps(run: Run, images: list[np.ndarray], steps: list[int] | None, *, label: str, title: str, cmap: str,
          limits: tuple[float, float], titles: list[str] | None = None, marks: list | None = None,
          level: float | None = None):
    extent = _extent(run)
    width, height = abs(extent[1] - extent[0]), abs(extent[3] - extent[2])
    aspect = "equal" if 0.2 <= width / max(height, 1e-300) <= 5 else "auto"
    titles = titles or [f"t = {run.time[k]:g} s" for k in steps]
    fig, axes = new_figure(3.4 * len(images) + 1.0, 3.6, ncols=len(images), squeeze=False, sharey=True)
    for j, (ax, img, name) in enumerate(zip(axes[0], images, titles)):
        im = _draw(ax, run, img, cmap, limits, aspect)
        if marks is not None and marks[j] is not None:
            ax.plot(*run.coords[marks[j]], marker="x", color="c", ms=9, mew=2, ls="none")
        ax.set(xlabel=run.axis_label("x"), title=name)
    axes[0][0].set_ylabel(run.axis_label("y"))
    bar = fig.colorbar(im, ax=list(axes[0]), label=label, shrink=0.9)
    if level is not None:
        bar.ax.axhline(level, color="c", lw=2)
    fig.suptitle(title, fontsize=10)
    return fig


def _where(run: Run) -> str:
    if run.is_grid:
        return f"over the {run.grid_shape[0]} x {run.grid_shape[1]} grid"
    return f"on the {run.n_x} scattered nodes (a triangulation)"


def _limits(images: list[np.ndarray]) -> tuple[float, float]:
    lo, hi = min(float(i.min()) for i in images), max(float(i.max()) for i in images)
    return (lo, hi) if hi > lo else (lo - 0.5, hi + 0.5)


def _state_maps(run: Run) -> tuple[list[int], list[np.ndarray], list[np.ndarray] | None, tuple[float, float]]:
    """Snapshots of the nominal and of the feedback controller's mean on one colour scale, so the
    two figures read against each other."""
    steps = run.snapshots(start=True)
    x_nom = run.nominal["x"]
    nominal = [_image(run, x_nom[k]) for k in steps]
    g = run.group(run.feedback) if run.feedback is not None else None
    mean = [_image(run, g["state_mean"][k]) for k in steps] if g is not None else None
    return steps, nominal, mean, _limits(nominal + (mean or []))


def _times(run: Run, steps: list[int]) -> str:
    return ", ".join(f"{run.time[k]:g} s" for k in steps)


def field_nominal(run: Run):
    if not run.is_field:
        return None
    steps, nominal, _, limits = _state_maps(run)
    fig = _maps(run, nominal, steps, label=run.value_label(), title="Nominal state (noise-free, open loop)",
                cmap="inferno", limits=limits)
    return fig, f"The noise-free nominal {run.value_label()} {_where(run)} at t = {_times(run, steps)}."


def field_mean(run: Run):
    if not run.is_field or run.feedback is None:
        return None
    steps, _, mean, limits = _state_maps(run)
    name = run.label(run.feedback)
    fig = _maps(run, mean, steps, label=run.value_label("mean "), title=f"Monte Carlo mean, {name}",
                cmap="inferno", limits=limits)
    return fig, (f"Mean {run.value_label()} over {run.runs} Monte Carlo runs of the {name} controller at "
                 f"t = {_times(run, steps)}, on the colour scale of the nominal's maps.")


def field_std(run: Run):
    if not run.is_field or run.feedback is None:
        return None
    steps = run.snapshots(start=True)
    std = run.group(run.feedback)["state_std"]
    images = [_image(run, std[k]) for k in steps]
    hi = max(float(i.max()) for i in images)
    name = run.label(run.feedback)
    fig = _maps(run, images, steps, label=run.value_label("std of "), title=f"Monte Carlo spread, {name}",
                cmap="viridis", limits=(0.0, hi if hi > 0 else 1.0))
    return fig, (f"Standard deviation over {run.runs} Monte Carlo runs of {run.value_label()} under the {name} "
                 f"controller at t = {_times(run, steps)}.")


def _window(run: Run) -> tuple[np.ndarray, str]:
    """The steps a worst deviation is taken over: the hold window (k >= 1), else every k >= 1."""
    k = np.arange(1, len(run.time))
    if run.hold_start is not None:
        held = k[run.time[k] >= run.hold_start - 1e-9 * max(1.0, run.dt)]
        if held.size:
            return held, f"over the hold window (t ≥ {run.hold_start:g} s)"
    return k, "over the horizon"


def worst_deviation(run: Run, name: str | None) -> np.ndarray:
    """Per state, the max over the hold window of ``|x_nominal - target|`` (``name`` None) or of
    ``|mean - target| + 2 std`` under controller ``name``: (n_x,), one time step read at a time
    (cached on the run)."""
    cache = run.__dict__.setdefault("_cache", {})
    key = ("worst", name)
    if key not in cache:
        steps, _ = _window(run)
        worst = np.zeros(run.n_x)
        if name is None:
            x = run.nominal["x"]
            for k in steps:
                np.maximum(worst, np.abs(np.asarray(x[k], float) - run.target), out=worst)
        else:
            g = run.group(name)
            mean, std = g["state_mean"], g["state_std"]
            for k in steps:
                np.maximum(worst, np.abs(np.asarray(mean[k], float) - run.target) + 2.0 * np.asarray(std[k], float),
                           out=worst)
        cache[key] = worst
    return cache[key]


def field_worst_deviation(run: Run):
    if not run.is_field:
        return None
    _, window = _window(run)
    panels = [("nominal (noise-free)", None)]
    if run.feedback is not None:
        panels.append((f"{run.label(run.feedback)}: |mean| + 2σ", run.feedback))
    values = [worst_deviation(run, name) for _, name in panels]
    images = [_image(run, v) for v in values]
    hi = max(float(i.max()) for i in images)
    if run.band is not None:
        hi = max(hi, run.band)
    unit = f" [{run.state_unit}]" if run.state_unit else ""
    marks = [int(np.argmax(v)) for v in values]
    fig = _maps(run, images, None, label=f"max |x - target|{unit}", title=f"Worst deviation from the target {window}",
                cmap="magma", limits=(0.0, hi if hi > 0 else 1.0), titles=[t for t, _ in panels], marks=marks,
                level=run.band)
    band = f"; the band is ± {run.band:g}{(' ' + run.state_unit) if run.state_unit else ''}" if run.band else ""
    where = "; ".join(f"{t}: {float(v.max()):.3g} at {run.position(i)}" for (t, _), v, i in zip(panels, values, marks))
    return fig, (f"The largest deviation from the target of each point {window}, for the noise-free nominal and, "
                 f"under feedback, for the Monte Carlo mean plus two standard deviations ({where}; × marks it"
                 f"{band}, the line on the colour bar).")
