"""Matplotlib without pyplot: a new ``Figure`` on an Agg canvas, saved through an atomic write.

No global state: every figure owns its canvas, so rendering is safe to repeat and to run beside
other code that uses matplotlib.
"""

from __future__ import annotations

import io
import math
from pathlib import Path
from typing import Any

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ..artifacts import write_bytes_atomic

__all__ = ["DPI", "new_figure", "new_grid", "save_png", "png_bytes", "stride"]

DPI = 110


def new_figure(width: float, height: float, ncols: int = 1, **kw: Any) -> tuple[Figure, Any]:
    """A constrained-layout figure of ``width`` x ``height`` inches with one row of ``ncols`` axes."""
    fig = Figure(figsize=(width, height), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.subplots(1, ncols, **kw)


def new_grid(n: int, max_cols: int, width: float, height: float, **kw: Any) -> tuple[Figure, list]:
    """A constrained-layout figure of ``n`` axes in rows of at most ``max_cols``, each ``width`` x
    ``height`` inches; the unused axes of the last row are removed. Returns the ``n`` axes."""
    cols = max(1, min(n, max_cols))
    rows = math.ceil(n / cols)
    fig = Figure(figsize=(width * cols + 0.6, height * rows + 0.5), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    axes = list(fig.subplots(rows, cols, squeeze=False, **kw).ravel())
    for ax in axes[n:]:
        ax.remove()
    return fig, axes[:n]


def png_bytes(fig: Figure) -> bytes:
    """``fig`` as PNG bytes."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=DPI)
    return buffer.getvalue()


def save_png(fig: Figure, path: Path) -> Path:
    """Write ``fig`` as a PNG at ``path`` atomically."""
    return write_bytes_atomic(path, png_bytes(fig))


def stride(n: int, limit: int) -> int:
    """The step that keeps at most ``limit`` of ``n`` samples: a figure has a few hundred pixels
    per axis, so drawing more points (10^6 states) costs memory and time and shows nothing more."""
    return max(1, math.ceil(n / limit))
