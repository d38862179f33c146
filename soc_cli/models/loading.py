"""Resolving ``model.factory`` to a callable: a module name or a file, looked up beside the config.

The two forms, the search order and the error messages are documented in :mod:`soc_cli.models`.
Every failure is a :class:`~soc_cli.errors.ModelError` of one line that says what was looked
for and where, or which file raised what while it was imported.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.machinery
import importlib.util
import re
import sys
from contextlib import ExitStack, contextmanager
from pathlib import Path
from types import ModuleType
from typing import Any, Callable, Iterator

from ..errors import ModelError

__all__ = ["load_factory", "file_module_name"]

_KEY = "model.factory"
_FORMS = "'package.module:callable' or 'path/to/file.py:callable'"


def load_factory(text: str, base_dir: str | None, stack: ExitStack) -> Callable[..., Any]:
    """The callable named by a ``model.factory`` string.

    Parameters
    ----------
    text : str
        ``"package.module:callable"`` or ``"path/to/file.py:callable"``.
    base_dir : str or None
        Absolute directory of the config file, searched before the working directory; None
        when there is no config file.
    stack : contextlib.ExitStack
        Holds the directory the module was found in on ``sys.path`` until the caller has
        constructed the model (so a factory may import a sibling module lazily).

    Returns
    -------
    callable
    """
    target, _, attr = text.rpartition(":")  # rpartition: a Windows path has a colon of its own
    if not target or not attr.isidentifier():
        raise ModelError(f"{_KEY}: expected {_FORMS}, got {text!r}")
    importlib.invalidate_caches()  # a plugin file may have been written a moment ago
    if target.endswith(".py"):
        module, shown = _load_file(target, base_dir, stack)
    else:
        if not all(part.isidentifier() for part in target.split(".")):
            raise ModelError(f"{_KEY}: expected {_FORMS}, got {text!r}")
        module, shown = _load_module(target, base_dir, stack), target
    where = _where(module)
    factory = getattr(module, attr, None)
    if factory is None:
        raise ModelError(f"{_KEY}: module {shown!r}{where} has no callable {attr!r}")
    if not callable(factory):
        raise ModelError(f"{_KEY}: module {shown!r}{where} has no callable {attr!r} "
                         f"(found an object of type {type(factory).__name__})")
    return factory


def file_module_name(path: Path) -> str:
    """The ``sys.modules`` name a plugin file is loaded under: the same for the same resolved path."""
    stem = re.sub(r"\W", "_", path.stem)
    digest = hashlib.sha256(str(path).encode()).hexdigest()[:12]
    return f"_soc_plugin_{stem}_{digest}"


def _search_dirs(base_dir: str | None) -> list[tuple[Path, str]]:
    """The directories searched after the installed packages, each with how messages name it."""
    cwd = Path.cwd()
    if base_dir is None:
        return [(cwd, "the working directory")]
    beside = Path(base_dir)
    if beside == cwd:
        return [(cwd, "beside the config and the working directory")]
    return [(beside, "beside the config"), (cwd, "the working directory")]


def _looked(places: list[str]) -> str:
    return places[0] if len(places) == 1 else ", ".join(places[:-1]) + " and " + places[-1]


@contextmanager
def _on_sys_path(directory: Path) -> Iterator[None]:
    entry = str(directory)
    if entry in sys.path:
        yield
        return
    sys.path.insert(0, entry)  # first, as for a script: its siblings win over installed names
    try:
        yield
    finally:
        if entry in sys.path:
            sys.path.remove(entry)


def _where(module: ModuleType | None) -> str:
    """`` (/path/to/file.py)`` for messages, or nothing for a module without a file."""
    if module is None:
        return ""
    location = getattr(module, "__file__", None) or next(iter(getattr(module, "__path__", None) or []), None)
    return f" ({location})" if location else ""


def _origin(name: str) -> str:
    """Where a module that failed to import lives, found without executing anything again."""
    parts = name.split(".")
    for i in range(len(parts), 0, -1):
        parent = ".".join(parts[: i - 1])
        if parent and parent not in sys.modules:
            continue  # finding a submodule would import (re-run) its failed parent
        try:
            spec = importlib.util.find_spec(".".join(parts[:i]))
        except (ImportError, ValueError):
            spec = None
        if spec is not None:
            location = spec.origin or next(iter(spec.submodule_search_locations or []), None)
            return f" ({location})" if location and location != "namespace" else ""
    return ""


def _raised(shown: str, where: str, err: BaseException) -> ModelError:
    return ModelError(f"{_KEY}: importing {shown!r}{where} raised {type(err).__name__}: {err}")


class _TopLevelMissing(Exception):
    """The installed packages do not have the module's top-level package: search further."""


def _import(name: str, search_further: bool = False) -> ModuleType:
    top = name.partition(".")[0]
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as err:
        missing = err.name or ""
        if missing == top and search_further:
            raise _TopLevelMissing from None
        parent, _, leaf = missing.rpartition(".")
        if parent and (missing == name or name.startswith(missing + ".")):
            raise ModelError(f"{_KEY}: cannot import module {name!r} (package {parent!r}"
                             f"{_where(sys.modules.get(parent))} has no module {leaf!r})") from None
        raise _raised(name, _origin(name), err) from err
    except Exception as err:  # a plugin's SyntaxError or its own failure is bad input
        raise _raised(name, _origin(name), err) from err


def _load_module(name: str, base_dir: str | None, stack: ExitStack) -> ModuleType:
    try:
        return _import(name, search_further=True)
    except _TopLevelMissing:
        pass
    top = name.partition(".")[0]
    looked = ["the installed packages"]
    for directory, why in _search_dirs(base_dir):
        looked.append(f"{directory} ({why})")
        if importlib.machinery.PathFinder.find_spec(top, [str(directory)]) is not None:
            stack.enter_context(_on_sys_path(directory))
            return _import(name)
    raise ModelError(f"{_KEY}: cannot import module {name!r} (looked in {_looked(looked)})")


def _load_file(text: str, base_dir: str | None, stack: ExitStack) -> tuple[ModuleType, str]:
    given = Path(text)
    if given.is_absolute():
        if not given.is_file():
            raise ModelError(f"{_KEY}: file {text!r} not found")
        path = given.resolve()
    else:
        places = _search_dirs(base_dir)
        path = next((d / given for d, _ in places if (d / given).is_file()), None)
        if path is None:
            raise ModelError(f"{_KEY}: file {text!r} not found "
                             f"(looked in {_looked([f'{d} ({why})' for d, why in places])})")
        path = path.resolve()
    stack.enter_context(_on_sys_path(path.parent))
    name = file_module_name(path)
    if name in sys.modules:
        return sys.modules[name], path.stem
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise ModelError(f"{_KEY}: cannot load {str(path)!r} as a Python module")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # before it runs: dataclasses and pickle look the module up by name
    try:
        spec.loader.exec_module(module)
    except Exception as err:
        if sys.modules.get(name) is module:
            del sys.modules[name]
        raise _raised(path.stem, f" ({path})", err) from err
    return module, path.stem
