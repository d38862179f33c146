"""Black-box models: the interface, the registry of built-ins, plugin loading and checking.

A model is a noise-free simulator, batch-first (docs/design.md "Model plugin interface")::

    n_x, n_u, n_y: int; dt: float
    initial_state() -> (n_x,)
    step(x (B, n_x), u (B, n_u), k) -> (B, n_x)
    observe(x (B, n_x)) -> (B, n_y)

:func:`build_model` returns a :class:`CheckedModel`, which checks shapes, dtype and finiteness of
everything the model returns, turns a model's own exception into a :class:`ModelError` naming
the call and the time step, and validates the optional metadata once. Stages only ever see a
``CheckedModel``.

Model sources
-------------
``{"name": NAME, "params": {...}}``
    A built-in of :data:`BUILTIN_MODELS`, constructed with ``params``.
``{"factory": "package.module:callable", "params": {...}}``
    ``package.module`` is imported from the installed packages (``sys.path``); when its
    top-level package is not there, from beside the config file (``base_dir``), then from the
    working directory. That directory is put first on ``sys.path`` while the module is
    imported and the factory called, and taken off again.
``{"factory": "path/to/file.py:callable", "params": {...}}``
    The part before the last colon ends in ``.py``: a file. A relative path is looked up
    beside the config file, then in the working directory; an absolute one is taken as given.
    The file is loaded under a name derived from its resolved path (the same file always gives
    the same module, registered in ``sys.modules`` so dataclasses and pickle work); its own
    directory is first on ``sys.path`` while it is imported and the factory called, so it can
    import its sibling modules.

``{"command": ["program", "arg", ...], "params": {...}, "timeout_s": 60}``
    A simulator in any language, run as a child process that speaks the stdin/stdout protocol
    of :mod:`soc_cli.models.subprocess` (``params`` go to it as JSON in the handshake). A
    program named with a path is resolved against the config's directory, a bare name on
    ``PATH``; the child runs in the config's directory.
``{"name": "controlgym", "params": {"env": ID, ...}}``
    A controlgym environment as a black box (:mod:`soc_cli.models.controlgym`; optional extra).

A factory's ``callable(**params)`` must return a model. Without ``base_dir`` (a spec that comes
from no config file) the search is the installed packages, then the working directory.

Errors
------
Every failure is a :class:`~soc_cli.errors.ModelError` of one line, for example::

    model.factory: cannot import module 'heat2d' (looked in the installed packages,
        /abs/configs (beside the config) and /abs/cwd (the working directory))
    model.factory: file 'plugins/plate.py' not found (looked in /abs/configs (beside the
        config) and /abs/cwd (the working directory))
    model.factory: importing 'plate' (/abs/configs/plugins/plate.py) raised
        ModuleNotFoundError: No module named 'foo'
    model.factory: module 'plate' (/abs/configs/plugins/plate.py) has no callable 'make'

(each on one line). A module name, unlike a file, is cached by Python under that name: once
``mymodels`` is imported, another config's ``mymodels`` resolves to the same module.
"""

from __future__ import annotations

import inspect
import os
from contextlib import ExitStack
from typing import Any, Callable, Mapping, Protocol, runtime_checkable

import numpy as np

from ..errors import ModelError
from ..facts import DEFAULT_MODEL, MODEL_KEYS, MODEL_SOURCES, model_source
from ..numerics.threads import set_threads as set_step_threads
from .checked import CheckedModel
from .controlgym import make_controlgym
from .heat1d import Heat1D
from .heat2d import Heat2D
from .heat3d import Heat3D
from .loading import load_factory
from .subprocess import SubprocessModel

__all__ = ["Model", "CheckedModel", "build_model", "BUILTIN_MODELS", "MODEL_SOURCES", "SubprocessModel",
           "set_step_threads"]


@runtime_checkable
class Model(Protocol):
    n_x: int
    n_u: int
    n_y: int
    dt: float

    def initial_state(self) -> np.ndarray: ...

    def step(self, x: np.ndarray, u: np.ndarray, k: int) -> np.ndarray: ...

    def observe(self, x: np.ndarray) -> np.ndarray: ...


BUILTIN_MODELS: Mapping[str, Callable[..., Any]] = {"heat1d": Heat1D, "heat2d": Heat2D, "heat3d": Heat3D, "controlgym": make_controlgym}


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


def build_model(spec: Any, base_dir: str | os.PathLike[str] | None = None) -> CheckedModel:
    """Build a model from a ``model`` config section (or a plain dict of it).

    Parameters
    ----------
    spec : ModelSection or mapping
        ``{"name": "heat1d", "params": {...}}`` for a built-in, ``{"factory": "pkg.mod:fn"
        | "path/to/file.py:fn", "params": {...}}`` for a plugin, or ``{"command": [...],
        "params": {...}, "timeout_s": ...}`` for a simulator in a child process (module docstring).
    base_dir : str or path-like, optional
        The directory of the config file: a factory is looked up there before the working
        directory, and a command's relative program path is resolved (and the child run) there.
        None: the installed packages, then the working directory.

    Returns
    -------
    CheckedModel
        With ``spec`` (a plain copy of the section) and ``base_dir`` (absolute, or None), so that
        ``build_model(m.spec, base_dir=m.base_dir)`` rebuilds the same model.

    Raises
    ------
    ModelError
        The factory cannot be found or imported, the parameters do not fit, or the model breaks
        the plugin interface.
    """
    if hasattr(spec, "model_dump"):
        spec = spec.model_dump()
    spec = dict(spec)
    unknown = [key for key in spec if key not in MODEL_KEYS]
    if unknown:
        raise ModelError(f"model: unknown key {unknown[0]!r}; expected some of: {', '.join(MODEL_KEYS)}")
    try:
        source = model_source(spec)
    except ValueError as err:
        raise ModelError(f"model: {err}") from None
    params = dict(spec.get("params") or {})
    base = None if base_dir is None else os.path.abspath(os.fspath(base_dir))
    if base is not None and os.path.isfile(base):
        raise ValueError(f"build_model: base_dir must be the config file's directory, got the file {base}")
    return _BUILDERS[source](spec, params, base)


def _from_command(spec: dict[str, Any], params: dict[str, Any], base: str | None) -> CheckedModel:
    command = spec["command"]
    inner = SubprocessModel(command, params, spec.get("timeout_s"), base)
    try:
        return CheckedModel(inner, " ".join(command), spec=spec, base_dir=base)
    except BaseException:  # metadata CheckedModel refuses (n_u, dt, ...): stop the child now
        inner.close()
        raise


def _from_factory(spec: dict[str, Any], params: dict[str, Any], base: str | None) -> CheckedModel:
    with ExitStack() as stack:  # a plugin's directory stays on sys.path until it is built
        factory = load_factory(spec["factory"], base, stack)
        return CheckedModel(_construct(factory, params, spec["factory"]), spec["factory"], spec=spec, base_dir=base)


def _from_name(spec: dict[str, Any], params: dict[str, Any], base: str | None) -> CheckedModel:
    name = spec.get("name") or DEFAULT_MODEL
    if name not in BUILTIN_MODELS:
        others = " or ".join(f"model.{key}" for key in MODEL_SOURCES if key != "name")
        raise ModelError(f"model.name: unknown model {name!r}; built-ins are "
                         f"{', '.join(sorted(BUILTIN_MODELS))} (or use {others})")
    return CheckedModel(_construct(BUILTIN_MODELS[name], params, name), name, spec=spec, base_dir=base)


# How each source of facts.MODEL_SOURCES is built.
_BUILDERS: Mapping[str, Callable[[dict[str, Any], dict[str, Any], str | None], CheckedModel]] = {
    "name": _from_name, "factory": _from_factory, "command": _from_command,
}
if set(_BUILDERS) != set(MODEL_SOURCES):  # pragma: no cover - a source added to the table, not here
    raise ImportError(f"soc_cli.models: no builder for the model sources {sorted(set(MODEL_SOURCES) - set(_BUILDERS))}")
