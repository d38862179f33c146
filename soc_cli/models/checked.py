"""The framework's view of a model: its calls checked, its optional metadata validated once."""

from __future__ import annotations

import copy
from typing import Any, Callable, Mapping

import numpy as np

from ..errors import ModelError, NumericalError

__all__ = ["CheckedModel"]


class CheckedModel:
    """A model wrapped with the framework's checks (shapes, dtype, finiteness, exceptions).

    The optional metadata of the model plugin interface is read and validated here, once, and
    exposed with its default when the model does not give it (docs/models.md).

    Parameters
    ----------
    inner : object
        Anything with the attributes and methods of :class:`~soc_cli.models.Model`.
    label : str
        How messages name the model (``heat1d`` or the factory string).
    spec : mapping, optional
        The ``model`` section the model was built from (kept as a plain dict in :attr:`spec`).
    base_dir : str, optional
        The directory the factory was resolved against (the config file's), or None.

    Attributes
    ----------
    n_x, n_u, n_y : int
    dt : float
    coords : ndarray or None
        ``(n_x,)`` positions, or ``(n_x, d)`` with ``coords[i]`` the point of state ``i``;
        read-only.
    grid_shape : tuple of int or None
        The grid the state reshapes to in C order (``prod(grid_shape) == n_x``).
    state_name, state_unit, input_name, coords_unit : str
        Labels for plots and artifacts; defaults ``"state"``, ``""``, ``"input"`` and ``"m"``
        with coords, ``"index"`` without.
    u_lower, u_upper : ndarray or None
        ``(n_u,)`` input bounds (may be infinite); read-only.
    input_names, output_names : list of str
        ``n_u`` and ``n_y`` names; defaults ``u0, u1, ...`` and ``y0, y1, ...``.
    spec : dict or None
        The plain ``model`` section, so that ``build_model(m.spec, base_dir=m.base_dir)``
        rebuilds the same model (in a worker process, say).
    base_dir : str or None
    """

    def __init__(self, inner: Any, label: str, *, spec: Mapping[str, Any] | None = None,
                 base_dir: str | None = None) -> None:
        self.inner = inner
        self.label = label
        self.spec = copy.deepcopy(dict(spec)) if spec is not None else None
        self.base_dir = base_dir
        for attr in ("n_x", "n_u", "n_y"):
            value = getattr(inner, attr, None)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
                raise ModelError(f"model {label}: attribute {attr} must be a positive integer, got {value!r}")
        dt = getattr(inner, "dt", None)
        if isinstance(dt, bool) or not isinstance(dt, (int, float, np.floating)) or not np.isfinite(dt) or dt <= 0:
            raise ModelError(f"model {label}: attribute dt must be a positive finite number, got {dt!r}")
        for name in ("initial_state", "step", "observe"):
            if not callable(getattr(inner, name, None)):
                raise ModelError(f"model {label}: has no method {name}() (see the model plugin interface in README)")
        self.n_x, self.n_u, self.n_y, self.dt = int(inner.n_x), int(inner.n_u), int(inner.n_y), float(dt)
        self._last_k: int | None = None  # time of the state observe() is given, for messages
        x0 = self._call("initial_state()", inner.initial_state)
        self._x0 = self._check(x0, (self.n_x,), "initial_state()", None)
        self._x0.setflags(write=False)

        self.coords = self._coords()
        self.grid_shape = self._grid_shape()
        self.state_name = self._text("state_name", "state")
        self.state_unit = self._text("state_unit", "")
        self.input_name = self._text("input_name", "input")
        self.coords_unit = self._text("coords_unit", "m" if self.coords is not None else "index")
        if self.coords is None and getattr(inner, "coords_unit", None) is not None:
            raise ModelError(f"model {label}: optional attribute coords_unit is given but coords is not "
                             "(without coords the states are plotted by index)")
        self.u_lower = self._bounds("u_lower")
        self.u_upper = self._bounds("u_upper")
        if self.u_lower is not None and self.u_upper is not None and (self.u_lower > self.u_upper).any():
            raise ModelError(f"model {label}: optional attributes u_lower and u_upper: u_lower must not "
                             f"exceed u_upper, got {self.u_lower.tolist()} and {self.u_upper.tolist()}")
        self.input_names = self._names("input_names", self.n_u, "input", "u")
        self.output_names = self._names("output_names", self.n_y, "output", "y")

    # -- optional metadata, validated once ----------------------------------------------------

    def _bad(self, name: str, expected: str, got: str) -> ModelError:
        return ModelError(f"model {self.label}: optional attribute {name} must be {expected}, got {got}")

    def _float_array(self, name: str, expected: str) -> np.ndarray | None:
        value = getattr(self.inner, name, None)
        if value is None:
            return None
        try:
            arr = np.array(value, dtype=float)  # a copy: frozen below without freezing the model's own
        except (TypeError, ValueError):
            raise self._bad(name, expected, f"{type(value).__name__} {value!r:.60}") from None
        arr.setflags(write=False)
        return arr

    def _coords(self) -> np.ndarray | None:
        expected = f"finite floats of shape ({self.n_x},) or ({self.n_x}, d) with d >= 1"
        arr = self._float_array("coords", expected)
        if arr is None:
            return None
        if not (arr.shape == (self.n_x,) or (arr.ndim == 2 and arr.shape[0] == self.n_x and arr.shape[1] >= 1)):
            raise self._bad("coords", expected, f"shape {arr.shape}")
        if not np.isfinite(arr).all():
            raise self._bad("coords", expected, "non-finite values")
        return arr

    def _grid_shape(self) -> tuple[int, ...] | None:
        value = getattr(self.inner, "grid_shape", None)
        if value is None:
            return None
        expected = f"a tuple of positive integers whose product is n_x = {self.n_x}"
        if isinstance(value, (str, bytes)) or not isinstance(value, (tuple, list)) or not value or not all(
            isinstance(n, (int, np.integer)) and not isinstance(n, bool) and n > 0 for n in value
        ):
            raise self._bad("grid_shape", expected, repr(value))
        shape = tuple(int(n) for n in value)
        if int(np.prod(shape)) != self.n_x:
            raise self._bad("grid_shape", expected, f"{shape} (product {int(np.prod(shape))})")
        if self.coords is not None and self.coords.ndim == 2 and self.coords.shape[1] != len(shape):
            raise ModelError(
                f"model {self.label}: optional attribute coords must have shape ({self.n_x}, {len(shape)}) "
                f"to match grid_shape {shape}, got {self.coords.shape}"
            )
        return shape

    def _text(self, name: str, default: str) -> str:
        value = getattr(self.inner, name, None)
        if value is None:
            return default
        if not isinstance(value, str):
            raise self._bad(name, "a string", f"{value!r} ({type(value).__name__})")
        return str(value)

    def _bounds(self, name: str) -> np.ndarray | None:
        expected = f"floats of shape ({self.n_u},) (one per input; +-inf for none)"
        arr = self._float_array(name, expected)
        if arr is None:
            return None
        if arr.shape != (self.n_u,):
            raise self._bad(name, expected, f"shape {arr.shape}")
        if np.isnan(arr).any():
            raise self._bad(name, expected, "NaN")
        return arr

    def _names(self, name: str, n: int, what: str, prefix: str) -> list[str]:
        value = getattr(self.inner, name, None)
        if value is None:
            return [f"{prefix}{i}" for i in range(n)]
        expected = f"a list of {n} strings (one per {what})"
        if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple, np.ndarray)):
            raise self._bad(name, expected, f"{value!r:.60} ({type(value).__name__})")
        names = list(value)
        if len(names) != n or not all(isinstance(s, str) for s in names):
            raise self._bad(name, expected, f"{names!r:.80}")
        return [str(s) for s in names]

    # -- the checked black box ----------------------------------------------------------------

    def _call(self, what: str, fn: Callable[..., Any], *args: Any, k: int | None = None) -> Any:
        """``fn(*args)``; a model's own exception becomes a ModelError that names the call ``what``.
        ``k`` (observe, whose call has none): the time of the state, named also in a ModelError
        the model raises itself (a command model's)."""
        try:
            return fn(*args)
        except ModelError as err:
            if k is None:
                raise
            raise ModelError(f"{err} (at k={k})") from err
        except Exception as err:  # a plugin's own failure is bad input, not our bug
            at = "" if k is None else f" at k={k}"
            raise ModelError(f"model {self.label}: {what}{at} raised {type(err).__name__}: {err}") from err

    def _check(self, out: Any, shape: tuple[int, ...], what: str, k: int | None) -> np.ndarray:
        if not isinstance(out, np.ndarray):
            raise ModelError(f"model {self.label}: {what} must return a numpy array of shape {shape}, got {type(out).__name__}")
        if out.shape != shape:
            raise ModelError(f"model {self.label}: {what} returned shape {out.shape}, expected {shape}")
        if out.dtype != np.float64:
            if not np.issubdtype(out.dtype, np.number) or np.iscomplexobj(out):
                raise ModelError(f"model {self.label}: {what} returned dtype {out.dtype}, expected float64")
            out = out.astype(np.float64)
        if not np.isfinite(out).all():
            where = f" at k={k}" if k is not None else ""
            raise NumericalError(
                f"model {self.label}: {what} returned non-finite values{where} "
                "(the simulation diverged; try smaller controls, bounds or noise)"
            )
        return out

    def initial_state(self) -> np.ndarray:
        return self._x0.copy()

    def step(self, x: np.ndarray, u: np.ndarray, k: int) -> np.ndarray:
        """``(B, n_x), (B, n_u) -> (B, n_x)``; checked."""
        if not np.isfinite(u).all():
            raise NumericalError(
                f"the controls given to model {self.label} at k={k} are not finite "
                "(a corrupt upstream artifact, or gains that blew up; rerun the stage that made them)"
            )
        out = self._call(f"step(x, u, k={k})", self.inner.step, x, u, k)
        self._last_k = k + 1  # observe() has no k; name the time of the state it is given
        return self._check(out, x.shape, f"step(x, u, k={k})", k)

    def stepped_to(self, k: int) -> None:
        """Record that the states ``observe()`` is given next are at time ``k``: what its error
        messages name. ``step`` records it itself; a wrapper that steps the rollouts elsewhere
        (:class:`~soc_cli.executors.SpreadModel`, on the executor's workers) calls this."""
        self._last_k = int(k)

    def observe(self, x: np.ndarray) -> np.ndarray:
        """``(B, n_x) -> (B, n_y)``; checked. Its errors name the time of the state it is given
        (from the last step or :meth:`stepped_to`), the model's own errors too."""
        k = self._last_k
        out = self._call("observe(x)", self.inner.observe, x, k=k)
        return self._check(out, (x.shape[0], self.n_y), "observe(x)", k)

    def default_cost(self) -> dict | None:
        fn = getattr(self.inner, "default_cost", None)
        return dict(fn()) if callable(fn) else None
