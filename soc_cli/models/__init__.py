"""Black-box models: the interface, the registry of built-ins, plugin loading and checking.

A model is a noise-free simulator, batch-first (DESIGN.md "Model plugin interface")::

    n_x, n_u, n_y: int; dt: float
    initial_state() -> (n_x,)
    step(x (B, n_x), u (B, n_u), k) -> (B, n_x)
    observe(x (B, n_x)) -> (B, n_y)

:func:`build_model` returns a :class:`CheckedModel`, which checks shapes, dtype and finiteness of
everything the model returns and turns a model's own exception into a :class:`ModelError`
naming the call and the time step. Stages only ever see a ``CheckedModel``.
"""

from __future__ import annotations

import importlib
import inspect
import os
import sys
from typing import Any, Callable, Mapping, Protocol, runtime_checkable

import numpy as np

from ..errors import ModelError, NumericalError
from .heat1d import Heat1D

__all__ = ["Model", "CheckedModel", "build_model", "BUILTIN_MODELS"]


@runtime_checkable
class Model(Protocol):
    n_x: int
    n_u: int
    n_y: int
    dt: float

    def initial_state(self) -> np.ndarray: ...

    def step(self, x: np.ndarray, u: np.ndarray, k: int) -> np.ndarray: ...

    def observe(self, x: np.ndarray) -> np.ndarray: ...


BUILTIN_MODELS: Mapping[str, Callable[..., Any]] = {"heat1d": Heat1D}


class CheckedModel:
    """A model wrapped with the framework's checks (shapes, dtype, finiteness, exceptions).

    Parameters
    ----------
    inner : object
        Anything with the attributes and methods of :class:`Model`.
    label : str
        How messages name the model (``heat1d`` or the factory string).
    """

    def __init__(self, inner: Any, label: str) -> None:
        self.inner = inner
        self.label = label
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
        self.coords = self._optional_vector("coords", self.n_x)
        self.u_lower = self._optional_vector("u_lower", self.n_u)
        self.u_upper = self._optional_vector("u_upper", self.n_u)
        self.input_names = list(getattr(inner, "input_names", None) or [f"u{i}" for i in range(self.n_u)])
        self.output_names = list(getattr(inner, "output_names", None) or [f"y{i}" for i in range(self.n_y)])

    def _optional_vector(self, name: str, n: int) -> np.ndarray | None:
        value = getattr(self.inner, name, None)
        if value is None:
            return None
        arr = np.asarray(value, dtype=float)
        if arr.shape != (n,):
            raise ModelError(f"model {self.label}: optional attribute {name} must have shape ({n},), got {arr.shape}")
        return arr

    def _call(self, what: str, fn: Callable[..., Any], *args: Any) -> Any:
        try:
            return fn(*args)
        except ModelError:
            raise
        except Exception as err:  # a plugin's own failure is bad input, not our bug
            raise ModelError(f"model {self.label}: {what} raised {type(err).__name__}: {err}") from err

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

    def observe(self, x: np.ndarray) -> np.ndarray:
        """``(B, n_x) -> (B, n_y)``; checked."""
        out = self._call("observe(x)", self.inner.observe, x)
        return self._check(out, (x.shape[0], self.n_y), "observe(x)", self._last_k)

    def default_cost(self) -> dict | None:
        fn = getattr(self.inner, "default_cost", None)
        return dict(fn()) if callable(fn) else None


def _construct(factory: Callable[..., Any], params: Mapping[str, Any], label: str) -> Any:
    try:
        inspect.signature(factory).bind(**params)
    except TypeError as err:
        raise ModelError(f"model.params: {label} does not accept these parameters ({err})") from None
    except ValueError:  # builtins without a signature: let the call tell
        pass
    try:
        return factory(**params)
    except ModelError:
        raise
    except Exception as err:
        raise ModelError(f"model {label}: constructing it raised {type(err).__name__}: {err}") from err


def _import_from_here(module_name: str):
    """Import a factory's module; also from the working directory, as a user expects of
    ``factory: "mymodels.slab:make"`` next to their config (the console script's own path does
    not include it)."""
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        here = os.getcwd()
        if err.name != module_name.split(".")[0] or here in sys.path:
            raise
        sys.path.append(here)
        return importlib.import_module(module_name)


def build_model(spec: Any) -> CheckedModel:
    """Build a model from a ``model`` config section (or a plain dict of it).

    ``{"name": "heat1d", "params": {...}}`` takes a built-in; ``{"factory": "pkg.mod:fn",
    "params": {...}}`` imports ``pkg.mod`` and calls ``fn(**params)``.
    """
    if hasattr(spec, "model_dump"):
        spec = spec.model_dump()
    spec = dict(spec)
    params = dict(spec.get("params") or {})
    factory_path = spec.get("factory")
    if factory_path:
        module_name, _, attr = factory_path.partition(":")
        if not module_name or not attr:
            raise ModelError(f"model.factory: expected 'package.module:callable', got {factory_path!r}")
        try:
            module = _import_from_here(module_name)
        except Exception as err:
            raise ModelError(f"model.factory: cannot import module {module_name!r} ({type(err).__name__}: {err})") from None
        factory = getattr(module, attr, None)
        if not callable(factory):
            raise ModelError(f"model.factory: module {module_name!r} has no callable {attr!r}")
        label = factory_path
    else:
        name = spec.get("name") or "heat1d"
        if name not in BUILTIN_MODELS:
            raise ModelError(f"model.name: unknown model {name!r}; built-ins are {', '.join(sorted(BUILTIN_MODELS))} (or use model.factory)")
        factory, label = BUILTIN_MODELS[name], name
    inner = _construct(factory, params, label)
    return CheckedModel(inner, label)
