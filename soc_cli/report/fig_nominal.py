"""The nominal: the paper's Fig. (a) open-loop belief mean over position and time and (b) the
optimized open-loop control.

(a) needs one position axis: a 2-D model shows its nominal as field maps instead
(:mod:`.fig_fields`), and this figure is left out.
"""

from __future__ import annotations

import numpy as np

from .canvas import new_figure, stride
from .load import Run

__all__ = ["nominal_belief", "nominal_control"]

# Columns of the (time, position) image: more than the figure's pixels only cost memory.
MAX_POSITIONS = 2000


def nominal_belief(run: Run):
    if run.dims != 1:
        return None
    s = stride(run.n_x, MAX_POSITIONS)
    mean = np.asarray(run.nominal["belief_mean"], float)[:, ::s]
    fig, ax = new_figure(6.4, 4.6)
    mesh = ax.pcolormesh(run.coords[::s], run.time, mean, shading="nearest", cmap="inferno")
    fig.colorbar(mesh, ax=ax, label=run.value_label("belief mean "))
    if run.hold_start is not None:
        ax.axhline(run.hold_start, color="w", ls="--", lw=1, label=f"hold starts ({run.hold_start:g} s)")
        ax.legend(loc="lower right", fontsize=8)
    ax.set(xlabel=run.axis_label("position"), ylabel="time [s]", title="(a) Open-loop nominal belief mean")
    return fig, (f"Nominal belief mean (EnKF over the optimized open-loop control) of {run.value_label()} "
                 f"over position and time.")


def nominal_control(run: Run):
    u = np.asarray(run.nominal["u"], float)
    fig, ax = new_figure(6.4, 4.0)
    t = run.time[: u.shape[0] + 1]
    for i in range(u.shape[1]):
        # u_k holds over [t_k, t_{k+1}): a step plot shows what the simulator received.
        ax.stairs(u[:, i], t, label=run.input_names[i], lw=1.4, baseline=None)
    if run.hold_start is not None:
        ax.axvline(run.hold_start, color="0.5", ls="--", lw=1)
    ax.set(xlabel="time [s]", ylabel=f"{run.input_name} u", title="(b) Optimal open-loop control")
    ax.legend(fontsize=8, ncols=2 if u.shape[1] > 4 else 1)
    ax.grid(alpha=0.3)
    return fig, f"The optimized open-loop control, one line per input ({run.nominal.attrs.get('method', '?')} optimizer)."
