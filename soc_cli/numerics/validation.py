"""Checks of the numerics' arguments at their public entry points, one family for all of them.

In the style of SciPy's ``_are_validate_args``: each check returns the argument as a float
array (no copy of a float64 array) or raises with one line that names the routine, the matrix
and the expected and found shapes. Bad shapes and values are ``ValueError`` (the caller's
mistake); a non-finite model is :class:`~soc_cli.errors.NumericalError` (a corrupt upstream
result, named with the first time step where it is not finite).

Shapes are written with the sizes known to the routine and the symbols of the free ones:
``shape_text((251, None, 20), ("N+1", "n_y", "r"))`` is ``(251, n_y, 20)``.
"""

from __future__ import annotations

import operator
from typing import Sequence

import numpy as np

from soc_cli.errors import NumericalError

__all__ = ["shape_text", "array", "optional_array", "per_step", "system", "finite", "positive_int",
           "same_size"]

Shape = Sequence[int | None]


def shape_text(shape: Shape, symbols: Sequence[str] | None = None) -> str:
    """``(251, n_y, 20)``: the known sizes, and the symbol of each free one (None)."""
    symbols = symbols or ["?"] * len(shape)
    parts = [sym if n is None else str(n) for n, sym in zip(shape, symbols)]
    return "(" + ", ".join(parts) + ("," if len(parts) == 1 else "") + ")"


def array(routine: str, name: str, x: object, shape: Shape, symbols: Sequence[str] | None = None) -> np.ndarray:
    """``x`` as a float array of ``shape`` (None: any size on that axis), else ``ValueError``.

    ``symbols`` name the axes in the message (``("N", "r", "r")``), so that a free axis reads
    as its symbol.
    """
    a = np.asarray(x, dtype=float)
    if a.ndim != len(shape) or any(n is not None and n != m for n, m in zip(shape, a.shape)):
        raise ValueError(f"{routine}: {name} must have shape {shape_text(shape, symbols)}, found {a.shape}")
    return a


def optional_array(routine: str, name: str, x: object, shape: Shape,
                   symbols: Sequence[str] | None = None) -> np.ndarray | None:
    """:func:`array`, or None for None."""
    return None if x is None else array(routine, name, x, shape, symbols)


def per_step(routine: str, name: str, x: object, N: int, shape: tuple[int, ...]) -> np.ndarray:
    """A weight or bound given once ``shape`` or per step ``(N,) + shape``, as a ``(N,) + shape``
    array (a broadcast view of the one given once)."""
    a = np.asarray(x, dtype=float)
    if a.shape == shape:
        return np.broadcast_to(a, (N,) + shape)
    if a.shape == (N,) + shape:
        return a
    raise ValueError(f"{routine}: {name} must have shape {shape} or {(N,) + shape}, found {a.shape}")


def system(routine: str, A: object, B: object) -> tuple[np.ndarray, np.ndarray, int, int, int]:
    """A time-varying pair ``A (N, r, r)``, ``B (N, r, n_u)`` with ``N >= 1``: ``A, B, N, r, n_u``."""
    A = np.asarray(A, dtype=float)
    if A.ndim != 3 or A.shape[1] != A.shape[2] or A.shape[0] < 1:
        raise ValueError(f"{routine}: A must have shape (N, r, r) with N >= 1, found {A.shape}")
    N, r = A.shape[:2]
    B = array(routine, "B", B, (N, r, None), ("N", "r", "n_u"))
    return A, B, N, r, B.shape[2]


def finite(routine: str, name: str, x: np.ndarray, per_step: bool) -> None:
    """``NumericalError`` naming the first time step (``per_step``: axis 0) where ``x`` is not finite.

    Checked step by step, so a full-order ``(N, n_x, n_x)`` array costs no ``N n_x^2`` mask.
    """
    if per_step:
        bad = next((k for k in range(x.shape[0]) if not np.isfinite(x[k]).all()), None)
        if bad is None:
            return
        where = f"{name}[k={bad}]"
    else:
        if np.all(np.isfinite(x)):
            return
        where = name
    raise NumericalError(
        f"{routine}: {where} is not finite; the model (ROM or linearization) is corrupt, "
        "re-run the stage that produced it"
    )


def positive_int(routine: str, name: str, value: object) -> int:
    """``value`` as an int ``>= 1``, else ``ValueError``."""
    return _int_at_least(routine, name, value, 1)


def nonnegative_int(routine: str, name: str, value: object) -> int:
    """``value`` as an int ``>= 0``, else ``ValueError``."""
    return _int_at_least(routine, name, value, 0)


def _int_at_least(routine: str, name: str, value: object, low: int) -> int:
    try:
        n = operator.index(value)
    except TypeError:
        raise ValueError(f"{routine}: {name} must be an integer, found {value!r}") from None
    if n < low:
        raise ValueError(f"{routine}: {name} must be >= {low}, found {n}")
    return n


def same_size(routine: str, what: str, sizes: dict[str, int]) -> int:
    """The one size that every entry of ``sizes`` (``{"A": r, "C": r'}``) has, else ``ValueError``
    naming them (``what``: the size's symbol, e.g. ``"r"``)."""
    values = set(sizes.values())
    if len(values) != 1:
        found = ", ".join(f"{k}: {v}" for k, v in sizes.items())
        raise ValueError(f"{routine}: {', '.join(sizes)} must agree on {what}, found {found}")
    return values.pop()
