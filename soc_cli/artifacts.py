"""HDF5 artifacts: schemas, provenance, atomic writes, validating reads.

The only module that imports h5py. Every artifact carries root attributes ``schema``,
``soc_version``, ``created``, ``config_yaml`` (resolved config), ``config_sha256`` (hash of the
config sections that feed its stage), ``upstream_sha256`` (JSON: file hash of each upstream
artifact) and ``seed``; every dataset carries a ``dims`` attribute (e.g. ``"time,state"``).

Writes go to a temporary file in the same directory, are flushed and fsynced, then renamed over
the real name, so a crash at any moment leaves either the old file or the new one.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import h5py
import numpy as np

from ._version import __version__
from .errors import ArtifactError
from .facts import BY_KIND

__all__ = [
    "Provenance", "Artifact", "Header", "LazyArray", "write_artifact", "read_artifact", "read_header", "load_artifact",
    "file_sha256", "write_text_atomic", "write_bytes_atomic", "clean_temporaries", "schema_of", "kind_of_schema",
    "read_h5_arrays",
]

_TMP = re.compile(r"^\.(?P<name>.+)\.tmp\.(?P<pid>\d+)$")


@dataclass(frozen=True)
class Provenance:
    """Where an artifact comes from."""

    config_yaml: str
    config_sha256: str
    seed: int | None
    upstream_sha256: Mapping[str, str]
    overrides: Mapping[str, Any] = field(default_factory=dict)
    forced: tuple[str, ...] = ()
    environment: Mapping[str, str] = field(default_factory=dict)


@dataclass
class Artifact:
    """A validated artifact read into memory."""

    path: Path
    kind: str
    data: dict[str, Any]          # dataset name -> array; group name -> dict of arrays
    attrs: dict[str, Any]         # root attributes (provenance decoded)

    def __getitem__(self, name: str) -> Any:
        if name in self.data:
            return self.data[name]
        if name in self.attrs:
            return self.attrs[name]
        raise KeyError(f"{self.path.name} has no dataset or attribute {name!r}; datasets: "
                       f"{', '.join(self.data)}; attributes: {', '.join(self.attrs)}")

    def __contains__(self, name: str) -> bool:
        return name in self.data or name in self.attrs

    def keys(self) -> list[str]:
        """Dataset (and group) names, then attribute names."""
        return list(self.data) + [k for k in self.attrs if k not in self.data]

    @property
    def arrays(self) -> dict[str, Any]:
        return self.data

    @property
    def upstream(self) -> dict[str, str]:
        return self.attrs.get("upstream_sha256", {})


def read_h5_arrays(path: str | Path, names: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The root datasets ``names`` of a plain HDF5 file (not an artifact) that it holds, as
    arrays (``soc identify --data``); h5py's own errors propagate."""
    with h5py.File(path, "r") as fh:
        return {k: np.asarray(fh[k][()]) for k in names if k in fh and isinstance(fh[k], h5py.Dataset)}


def file_sha256(path: str | Path) -> str:
    """sha256 of a file's bytes (artifacts are identified by their content)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _temporary(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp.{os.getpid()}")


def _writer_alive(pid: int) -> bool:
    """Whether another process with this pid exists (ours never has a write in flight here)."""
    if pid == os.getpid():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def clean_temporaries(run_dir: str | Path) -> list[Path]:
    """Remove temporary files left by writers that died (their process is gone)."""
    removed = []
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        return removed
    for entry in run_dir.iterdir():
        match = _TMP.match(entry.name)
        if not match:
            continue
        if _writer_alive(int(match["pid"])):
            continue
        try:
            entry.unlink()
            removed.append(entry)
        except OSError:
            pass
    return removed


def _write_group(group: h5py.Group, items: Mapping[str, Any]) -> None:
    for name, value in items.items():
        if isinstance(value, Mapping):
            _write_group(group.create_group(name), value)
            continue
        array, dims = value
        array = np.asarray(array)
        if array.dtype.kind == "f":
            array = array.astype(np.float64, copy=False)
        ds = group.create_dataset(name, data=array)
        if len(dims.split(",")) != array.ndim:
            raise ValueError(f"dims {dims!r} do not match the {array.ndim}-d dataset {name!r}")
        ds.attrs["dims"] = dims


def write_artifact(path: str | Path, kind: str, datasets: Mapping[str, Any], attrs: Mapping[str, Any],
                   provenance: Provenance) -> Path:
    """Write an artifact atomically.

    Parameters
    ----------
    path : path of the artifact
    kind : an artifact kind of :data:`soc_cli.facts.STAGES` (``nominal``, ``rom``, ...)
    datasets : mapping name -> ``(array, dims)`` or name -> mapping (an HDF5 group)
    attrs : extra root attributes (numbers, strings, bools)
    provenance : Provenance
    """
    with _atomic(path) as tmp:
        with h5py.File(tmp, "w", track_order=True) as fh:
            fh.attrs["schema"] = BY_KIND[kind].schema
            fh.attrs["soc_version"] = __version__
            fh.attrs["created"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
            fh.attrs["config_yaml"] = provenance.config_yaml
            fh.attrs["config_sha256"] = provenance.config_sha256
            fh.attrs["upstream_sha256"] = json.dumps(dict(provenance.upstream_sha256), sort_keys=True)
            if provenance.seed is not None:
                fh.attrs["seed"] = int(provenance.seed)
            if provenance.overrides:
                fh.attrs["overrides"] = json.dumps(dict(provenance.overrides), sort_keys=True)
            if provenance.forced:
                fh.attrs["forced"] = json.dumps(list(provenance.forced))
            if provenance.environment:
                fh.attrs["environment"] = json.dumps(dict(provenance.environment), sort_keys=True)
            for key, value in attrs.items():
                fh.attrs[key] = value
            _write_group(fh, datasets)
            fh.flush()
    return Path(path)


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write a text file atomically (same temporary-rename protocol as the artifacts)."""
    return write_bytes_atomic(path, text.encode())


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """Write a file atomically (same temporary-rename protocol as the artifacts)."""
    with _atomic(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
    return Path(path)


@contextlib.contextmanager
def _atomic(path: str | Path):
    """Yield a temporary path beside ``path``; on success fsync it and rename it over ``path``.

    On any failure the temporary is removed and ``path`` is untouched.
    """
    path = Path(path)
    tmp = _temporary(path)
    try:
        yield tmp
        with open(tmp, "rb+") as raw:
            os.fsync(raw.fileno())
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _decode(value: Any) -> Any:
    if isinstance(value, bytes):
        return value.decode()
    if isinstance(value, np.generic):
        return value.item()
    return value


class LazyArray:
    """A dataset left on disk: ``shape``, ``dtype``, ``ndim``, and reads on indexing.

    ``lazy[k]`` or ``lazy[:, i]`` reads just that part; ``np.asarray(lazy)`` reads it all. For
    readers of large artifacts (the report at 10^6 states) that need a few rows of a dataset.
    """

    def __init__(self, path: Path, name: str, shape: tuple[int, ...], dtype: np.dtype) -> None:
        self.path, self.name, self.shape, self.dtype = path, name, tuple(shape), np.dtype(dtype)

    @property
    def ndim(self) -> int:
        return len(self.shape)

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, index: Any) -> np.ndarray:
        try:
            with h5py.File(self.path, "r") as fh:
                ds = fh[self.name]
                return np.asarray(ds[()])[index] if _fancy(index) else ds[index]
        except OSError as err:
            raise ArtifactError(f"{self.path}: dataset {self.name!r} cannot be read ({err})") from None

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        out = self[()]
        return out if dtype is None else out.astype(dtype)

    def __repr__(self) -> str:
        return f"LazyArray({self.path.name}:{self.name}, shape={self.shape}, dtype={self.dtype})"


def _fancy(index: Any) -> bool:
    """Whether h5py cannot read ``index`` itself (steps, arrays, negative indices)."""
    parts = index if isinstance(index, tuple) else (index,)
    for part in parts:
        if isinstance(part, slice) and part.step not in (None, 1):
            return True
        if isinstance(part, (list, np.ndarray)) or (isinstance(part, (int, np.integer)) and part < 0):
            return True
    return False


def _read_group(group: h5py.Group, path: Path | None = None, lazy_bytes: int | None = None) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, item in group.items():
        if isinstance(item, h5py.Group):
            out[name] = _read_group(item, path, lazy_bytes)
        elif lazy_bytes is not None and item.size * item.dtype.itemsize > lazy_bytes:
            out[name] = LazyArray(path, item.name, item.shape, item.dtype)
        else:
            out[name] = item[()]
    return out


def _check_contents(path: Path, kind: str, data: dict[str, Any]) -> None:
    """Numeric, finite datasets whose shapes agree with each other (a damaged or foreign file
    is refused here, naming the dataset, rather than failing deep inside a stage)."""
    sizes: dict[str, tuple[int, str]] = {}
    facts = BY_KIND[kind]
    present = {n: spec for n, spec in facts.optional.items() if n in data}
    for name, spec in {**facts.datasets, **present}.items():
        arr = data[name]
        if not isinstance(arr, (np.ndarray, LazyArray)) or arr.dtype.kind not in "fiub":
            raise ArtifactError(f"{path}: dataset {name!r} is not numeric; rerun `{facts.command}`")
        if isinstance(arr, np.ndarray) and arr.dtype.kind == "f" and not np.isfinite(arr).all():
            raise ArtifactError(f"{path}: dataset {name!r} has non-finite values; rerun `{facts.command}`")
        if arr.ndim != len(spec.shape):
            raise ArtifactError(f"{path}: dataset {name!r} has {arr.ndim} dimensions, expected {len(spec.shape)}")
        for sym, n in zip(spec.shape, arr.shape):
            key, n_val = ("N", n - 1) if sym == "N1" else (sym, n)
            seen, where = sizes.setdefault(key, (n_val, name))
            if seen != n_val:
                raise ArtifactError(
                    f"{path}: datasets {where!r} {data[where].shape} and {name!r} {arr.shape} disagree on "
                    f"{key} ({seen} vs {n_val}); rerun `{facts.command}`"
                )


@dataclass(frozen=True)
class Header:
    """An artifact's provenance, read without its datasets (cheap at any size).

    ``overrides``: the command-line overrides it was made with (dotted key -> value);
    ``forced``: the stale upstream artifacts a ``--force`` run accepted.
    """

    path: Path
    kind: str
    attrs: dict[str, Any]         # root attributes, provenance decoded

    @property
    def config_sha256(self) -> str:
        return self.attrs["config_sha256"]

    @property
    def upstream(self) -> dict[str, str]:
        return self.attrs["upstream_sha256"]

    @property
    def overrides(self) -> dict[str, Any]:
        return self.attrs["overrides"]

    @property
    def forced(self) -> list[str]:
        return self.attrs["forced"]

    @property
    def seed(self) -> int | None:
        seed = self.attrs.get("seed")
        return None if seed is None or seed < 0 else int(seed)


def _open(path: Path, kind: str):
    facts = BY_KIND[kind]
    if not path.exists():
        raise ArtifactError(f"{path}: not found; run `{facts.command}` first (or `soc run`)")
    if not path.is_file():
        raise ArtifactError(f"{path}: is not a file")
    try:
        return h5py.File(path, "r")
    except OSError:
        raise ArtifactError(f"{path}: not a readable HDF5 file (truncated or corrupt); rerun `{facts.command}`") from None


def _attrs(path: Path, kind: str, fh) -> dict[str, Any]:
    """Root attributes, schema checked, provenance decoded."""
    facts = BY_KIND[kind]
    attrs = {k: _decode(v) for k, v in fh.attrs.items()}
    schema = attrs.get("schema")
    if schema != facts.schema:
        if isinstance(schema, str) and schema.rsplit("/", 1)[0] == f"soc/{kind}":
            raise ArtifactError(f"{path}: schema {schema!r} is not supported (expected {facts.schema!r}); rerun `{facts.command}`")
        raise ArtifactError(f"{path}: expected a {kind} artifact (schema {facts.schema!r}), found schema {schema!r}")
    for key, default in (("upstream_sha256", "{}"), ("overrides", "{}"), ("forced", "[]"), ("environment", "{}")):
        try:
            attrs[key] = json.loads(attrs.get(key, default))
        except (TypeError, json.JSONDecodeError):
            raise ArtifactError(f"{path}: attribute {key} is not valid JSON; rerun `{facts.command}`") from None
    for key in ("config_yaml", "config_sha256"):
        if not isinstance(attrs.get(key), str):
            raise ArtifactError(f"{path}: provenance attribute {key!r} is missing; rerun `{facts.command}`")
    return attrs


def _check_datasets(path: Path, kind: str, fh) -> None:
    facts = BY_KIND[kind]
    present = {n: spec for n, spec in facts.optional.items() if n in fh}
    for name, spec in {**facts.datasets, **present}.items():
        if name not in fh:
            raise ArtifactError(f"{path}: dataset {name!r} is missing; rerun `{facts.command}`")
        found = _decode(fh[name].attrs.get("dims"))
        if found != spec.dims:
            raise ArtifactError(f"{path}: dataset {name!r} has dims {found!r}, expected {spec.dims!r}")


def _read(path: Path, kind: str, data: bool, lazy_bytes: int | None) -> tuple[dict[str, Any], dict[str, Any]]:
    """Root attributes (schema checked, provenance decoded) and, with ``data``, the datasets
    (contents checked); the required datasets' presence and dims are checked either way."""
    fh = _open(path, kind)
    try:
        with fh:
            attrs = _attrs(path, kind, fh)
            _check_datasets(path, kind, fh)
            datasets = _read_group(fh, path, lazy_bytes) if data else {}
        if data:
            _check_contents(path, kind, datasets)
    except ArtifactError:
        raise
    except (OSError, KeyError, ValueError) as err:
        raise ArtifactError(f"{path}: cannot be read ({err}); rerun `{BY_KIND[kind].command}`") from None
    return attrs, datasets


def read_header(path: str | Path, kind: str) -> Header:
    """An artifact's schema-checked provenance, without reading its datasets' values (their
    presence and dims are checked).

    Raises
    ------
    ArtifactError
        Missing, not HDF5, of another kind or schema version, or without provenance.
    """
    path = Path(path)
    attrs, _ = _read(path, kind, data=False, lazy_bytes=None)
    return Header(path, kind, attrs)


def read_artifact(path: str | Path, kind: str, lazy_bytes: int | None = None) -> Artifact:
    """Read and validate an artifact of ``kind``.

    ``lazy_bytes``: datasets larger than this stay on disk as :class:`LazyArray` (their
    contents are then not checked for finiteness). None reads everything.

    Raises
    ------
    ArtifactError
        Missing, not HDF5, truncated, of another kind or schema version, or missing datasets.
    """
    path = Path(path)
    attrs, data = _read(path, kind, data=True, lazy_bytes=lazy_bytes)
    return Artifact(path, kind, data, attrs)


def kind_of_schema(schema: Any) -> str | None:
    """The artifact kind whose schema is ``schema``, or None."""
    return next((k for k, f in BY_KIND.items() if f.schema == schema), None)


def load_artifact(path: str | Path, lazy_bytes: int | None = None) -> Artifact:
    """Read any soc artifact, its kind taken from its schema (the Python API's reader).

    ``art["u"]`` is a dataset (an array; a group is a dict of arrays), ``art["cost"]`` an
    attribute when no dataset has that name; ``art.arrays`` and ``art.attrs`` hold them apart.
    ``lazy_bytes``: datasets larger than this stay on disk as :class:`LazyArray` (read a slice
    with ``art["x"][k]``); None reads everything.

    Raises
    ------
    ArtifactError
        Not found, not HDF5, not a soc artifact, or damaged.
    """
    path = Path(path)
    schema = schema_of(path)
    kind = kind_of_schema(schema)
    if kind is None:
        known = ", ".join(f.schema for f in BY_KIND.values())
        raise ArtifactError(f"{path}: schema {schema!r} is not a soc artifact schema (known: {known})")
    return read_artifact(path, kind, lazy_bytes)


def schema_of(path: str | Path) -> str | None:
    """The ``schema`` attribute of an HDF5 file, or an ArtifactError if it is not one."""
    path = Path(path)
    if not path.is_file():
        raise ArtifactError(f"{path}: not found" if not path.exists() else f"{path}: is not a file")
    try:
        with h5py.File(path, "r") as fh:
            return _decode(fh.attrs.get("schema"))
    except OSError:
        raise ArtifactError(f"{path}: not a readable HDF5 file (truncated or corrupt)") from None
