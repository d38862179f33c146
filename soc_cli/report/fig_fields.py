"""Field maps of a 2-D model (``figures/field_*.png``): the nominal state, the Monte Carlo mean and
its spread at t = 0, the hold start (mid-horizon without one) and the end.

Drawn when evaluation.h5's ``coords`` is ``(n_x, 2)`` and its ``grid_shape`` has two entries
``(rows, cols)``: a state vector reshapes in C order (``i = row * cols + col``, rows along y,
columns along x), so ``coords[:cols, 0]`` are the column positions and ``coords[::cols, 1]`` the
row positions. A 1-D model has no such figures.

Only the few snapshots shown are reshaped, each a view of one time step, and a map is thinned
to at most :data:`MAX_PIXELS` per axis before drawing: a 1000 x 1000 plate costs a few
state-sized rows, never ``n_x x n_x`` or ``(N+1) x n_x`` copies.
"""

from __future__ import annotations

import numpy as np

from .canvas import new_figure, stride
from .load import Run

__all__ = ["field_nominal", "field_mean", "field_std", "MAX_PIXELS"]

# Per axis of a drawn map: about the panel's pixels at the report's DPI.
MAX_PIXELS = 400


def _edges(centres: np.ndarray) -> tuple[float, float]:
    """Outer edges of cells centred on ``centres`` (evenly spaced, ascending or descending)."""
    half = (centres[-1] - centres[0]) / (2 * (centres.size - 1)) if centres.size > 1 else 0.5
    return float(centres[0] - half), float(centres[-1] + half)


def _extent(run: Run) -> tuple[float, float, float, float]:
    """(left, right, bottom, top) for ``imshow(origin="lower")``: row 0 at ``coords[0, 1]``."""
    cols = run.grid_shape[1]
    return (*_edges(run.coords[:cols, 0]), *_edges(run.coords[::cols, 1]))


def _image(run: Run, state: np.ndarray) -> np.ndarray:
    """``state`` (n_x,) as a (rows, cols) map, thinned for drawing (a strided view)."""
    s = stride(max(run.grid_shape), MAX_PIXELS)
    return np.asarray(state, float).reshape(run.grid_shape)[::s, ::s]


def _maps(run: Run, images: list[np.ndarray], steps: list[int], *, label: str, title: str, cmap: str,
          limits: tuple[float, float]):
    extent = _extent(run)
    width, height = abs(extent[1] - extent[0]), abs(extent[3] - extent[2])
    aspect = "equal" if 0.2 <= width / max(height, 1e-300) <= 5 else "auto"
    fig, axes = new_figure(3.4 * len(steps) + 1.0, 3.6, ncols=len(steps), squeeze=False, sharey=True)
    for ax, img, k in zip(axes[0], images, steps):
        im = ax.imshow(img, origin="lower", extent=extent, cmap=cmap, vmin=limits[0], vmax=limits[1],
                       aspect=aspect, interpolation="nearest")
        ax.set(xlabel=run.axis_label("x"), title=f"t = {run.time[k]:g} s")
    axes[0][0].set_ylabel(run.axis_label("y"))
    fig.colorbar(im, ax=list(axes[0]), label=label, shrink=0.9)
    fig.suptitle(title, fontsize=10)
    return fig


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
    return fig, (f"The noise-free nominal {run.value_label()} over the {run.grid_shape[0]} x {run.grid_shape[1]} "
                 f"grid at t = {_times(run, steps)}.")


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
