"""What made the model: its code, hashed into every artifact's provenance (``model_sha256``).

- A plugin (``model.factory``): the module's file and, transitively, every ``.py`` file of the
  module's own directory that it imports (found with :mod:`ast`, so nothing is executed; an
  import of an installed package is not followed).
- A command model (``model.command``): the program file when it is named by a path, and every
  argument that names an existing file beside the config (``[python3, child.py]`` hashes
  ``child.py``), with the sibling imports of a ``.py`` one.
- A built-in (``model.name``): the soc version that carries it.

Files are keyed by their path relative to the config's directory when they are under it (so a
run directory moved with its config stays fresh), else absolute.
"""

from __future__ import annotations

import ast
import hashlib
import os
import shutil
import sys
from pathlib import Path
from typing import Any, Mapping

from .. import __version__

__all__ = ["model_code", "code_staleness"]

_MAX_FILES = 500
BUILTIN_KEY = "soc_cli"


def _sha(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _imported_names(path: Path) -> set[tuple[int, str]]:
    """(level, dotted name) of every import in a Python file; nothing on a syntax error."""
    try:
        tree = ast.parse(path.read_bytes(), filename=str(path))
    except (SyntaxError, ValueError, OSError):
        return set()
    out: set[tuple[int, str]] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update((0, alias.name) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            out.add((node.level, base))
            out.update((node.level, f"{base}.{alias.name}" if base else alias.name) for alias in node.names)
    return out


def _local_file(root: Path, here: Path, level: int, name: str) -> Path | None:
    """The ``.py`` file inside ``root`` that an import names, if any."""
    base = here if level else root
    for _ in range(max(level - 1, 0)):
        base = base.parent
    parts = [p for p in name.split(".") if p]
    if not parts:
        candidate = base / "__init__.py"
        return candidate if level and candidate.is_file() else None
    stem = base.joinpath(*parts)
    for candidate in (stem.with_suffix(".py"), stem / "__init__.py"):
        try:
            inside = candidate.resolve().is_relative_to(root)
        except OSError:
            inside = False
        if inside and candidate.is_file():
            return candidate.resolve()
    return None


def _with_siblings(start: Path) -> list[Path]:
    """``start`` and the files of its directory it imports, transitively."""
    root = start.parent.resolve()
    seen: list[Path] = []
    todo = [start.resolve()]
    while todo and len(seen) < _MAX_FILES:
        path = todo.pop()
        if path in seen:
            continue
        seen.append(path)
        if path.suffix != ".py":
            continue
        for level, name in _imported_names(path):
            found = _local_file(root, path.parent, level, name)
            if found is not None and found not in seen:
                todo.append(found)
    return seen


def _key(path: Path, base_dir: str | None) -> str:
    if base_dir is not None:
        try:
            return str(path.relative_to(Path(base_dir).resolve()))
        except ValueError:
            pass
    return str(path)


def _plugin_file(factory: str, base_dir: str | None) -> Path | None:
    target = factory.rpartition(":")[0]
    if target.endswith(".py"):
        given = Path(target)
        if given.is_absolute():
            return given if given.is_file() else None
        for directory in ([Path(base_dir)] if base_dir else []) + [Path.cwd()]:
            if (directory / given).is_file():
                return directory / given
        return None
    module = sys.modules.get(target)
    location = getattr(module, "__file__", None)
    return Path(location) if location else None


def _command_files(command: list[str], base_dir: str | None) -> list[Path]:
    base = Path(base_dir or os.getcwd())
    files: list[Path] = []
    program = command[0] if command else ""
    if os.sep in program:
        path = Path(program).expanduser()
        files.append(path if path.is_absolute() else base / path)
    for arg in command[1:]:
        if not isinstance(arg, str) or not arg or arg.startswith("-"):
            continue
        path = Path(arg).expanduser()
        path = path if path.is_absolute() else base / path
        try:
            if path.is_file():
                files.append(path)
        except OSError:
            pass
    if not files and program:
        found = shutil.which(program)
        if found is not None:
            files.append(Path(found))
    return [p for p in files if p.is_file()]


def model_code(spec: Mapping[str, Any] | None, base_dir: str | None) -> dict[str, str]:
    """The model's code: file -> sha256 (a plugin or command model), or ``{"soc_cli": version}``
    for a built-in. ``spec`` is the model section as a plain mapping (``CheckedModel.spec``)."""
    spec = dict(spec or {})
    starts: list[Path] = []
    if spec.get("factory"):
        found = _plugin_file(str(spec["factory"]), base_dir)
        starts = [found] if found is not None else []
    elif spec.get("command"):
        starts = _command_files([str(a) for a in spec["command"]], base_dir)
    else:
        return {BUILTIN_KEY: f"version {__version__}"}
    out: dict[str, str] = {}
    for start in starts:
        for path in _with_siblings(start):
            key = _key(path.resolve(), base_dir)
            if key not in out:
                try:
                    out[key] = _sha(path)
                except OSError:
                    out[key] = "unreadable"
    return out


def code_staleness(recorded: Mapping[str, str] | None, current: Mapping[str, str]) -> str | None:
    """Why an artifact made with the model code ``recorded`` is stale against ``current``, or
    None (also when nothing was recorded: an artifact made before soc recorded the code)."""
    if recorded is None:
        return None
    if BUILTIN_KEY in recorded or BUILTIN_KEY in current:
        if recorded.get(BUILTIN_KEY) != current.get(BUILTIN_KEY):
            made = recorded.get(BUILTIN_KEY, "a plugin")
            now = current.get(BUILTIN_KEY, "a plugin")
            return f"the model's code changed since it was made (built-in of soc_cli {made} -> {now})"
        return None
    for key in sorted(set(recorded) | set(current)):
        if key not in current:
            return f"model file {key} is no longer part of the model (it was when the artifact was made)"
        if key not in recorded:
            return f"model file {key} is new since it was made"
        if recorded[key] != current[key]:
            return f"model file {key} changed since it was made"
    return None
