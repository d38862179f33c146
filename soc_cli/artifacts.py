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
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import h5py
import numpy as np

from . import __version__
from .errors import ArtifactError

__all__ = [
    "SCHEMAS", "FILENAMES", "Provenance", "Artifact", "write_artifact", "read_artifact",
    "file_sha256", "write_text_atomic", "write_bytes_atomic", "clean_temporaries", "schema_of",
]

SCHEMA_VERSION = 1
SCHEMAS = {kind: f"soc/{kind}/{SCHEMA_VERSION}" for kind in ("nominal", "rom", "gains", "evaluation")}
FILENAMES = {kind: f"{kind}.h5" for kind in SCHEMAS}
STAGE_OF = {"nominal": "optimize", "rom": "identify", "gains": "design", "evaluation": "evaluate"}

# Required datasets of each kind and their dims (validated on read). Evaluation groups are
# checked by the evaluate stage itself (their names depend on the controllers).
DATASETS: dict[str, dict[str, str]] = {
    "nominal": {
        "u": "time,input", "x": "time,state", "y": "time,output", "belief_mean": "time,state",
        "belief_std": "time,state", "cost_history": "iteration", "steps_history": "iteration",
    },
    "rom": {
        "markov": "time,time,output,input", "A": "time,rom,rom", "B": "time,rom,input",
        "C": "time,output,rom", "order": "time", "singular_values": "time,index",
    },
    "gains": {"L": "time,input,rom", "K": "time,rom,output", "S": "time,rom,rom", "P": "time,rom,rom"},
    "evaluation": {},
}

# Shapes of each kind's datasets in symbols; "N1" is N + 1. A symbol must take one value.
SHAPES: dict[str, dict[str, tuple[str, ...]]] = {
    "nominal": {"u": ("N", "n_u"), "x": ("N1", "n_x"), "y": ("N1", "n_y"), "belief_mean": ("N1", "n_x"),
                "belief_std": ("N1", "n_x"), "cost_history": ("I",), "steps_history": ("I",)},
    "rom": {"markov": ("N1", "N", "n_y", "n_u"), "A": ("N", "r", "r"), "B": ("N", "r", "n_u"),
            "C": ("N1", "n_y", "r"), "order": ("N1",), "singular_values": ("N1", "s")},
    "gains": {"L": ("N", "n_u", "r"), "K": ("N1", "r", "n_y"), "S": ("N1", "r", "r"), "P": ("N1", "r", "r")},
    "evaluation": {},
}

_TMP = re.compile(r"^\.(?P<name>.+)\.tmp\.(?P<pid>\d+)$")


@dataclass(frozen=True)
class Provenance:
    """Where an artifact comes from."""

    config_yaml: str
    config_sha256: str
    seed: int | None
    upstream_sha256: Mapping[str, str]


@dataclass
class Artifact:
    """A validated artifact read into memory."""

    path: Path
    kind: str
    data: dict[str, Any]          # dataset name -> array; group name -> dict of arrays
    attrs: dict[str, Any]         # root attributes (provenance decoded)

    def __getitem__(self, name: str) -> Any:
        return self.data[name]

    @property
    def upstream(self) -> dict[str, str]:
        return self.attrs.get("upstream_sha256", {})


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
    kind : one of ``SCHEMAS``
    datasets : mapping name -> ``(array, dims)`` or name -> mapping (an HDF5 group)
    attrs : extra root attributes (numbers, strings, bools)
    provenance : Provenance
    """
    with _atomic(path) as tmp:
        with h5py.File(tmp, "w", track_order=True) as fh:
            fh.attrs["schema"] = SCHEMAS[kind]
            fh.attrs["soc_version"] = __version__
            fh.attrs["created"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
            fh.attrs["config_yaml"] = provenance.config_yaml
            fh.attrs["config_sha256"] = provenance.config_sha256
            fh.attrs["upstream_sha256"] = json.dumps(dict(provenance.upstream_sha256), sort_keys=True)
            fh.attrs["seed"] = -1 if provenance.seed is None else int(provenance.seed)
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


def _read_group(group: h5py.Group) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, item in group.items():
        out[name] = _read_group(item) if isinstance(item, h5py.Group) else item[()]
    return out


def _check_contents(path: Path, kind: str, data: dict[str, Any]) -> None:
    """Numeric, finite datasets whose shapes agree with each other (a damaged or foreign file
    is refused here, naming the dataset, rather than failing deep inside a stage)."""
    sizes: dict[str, tuple[int, str]] = {}
    producer = STAGE_OF[kind]
    for name, symbols in SHAPES[kind].items():
        arr = data[name]
        if not isinstance(arr, np.ndarray) or arr.dtype.kind not in "fiub":
            raise ArtifactError(f"{path}: dataset {name!r} is not numeric; rerun `soc {producer}`")
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            raise ArtifactError(f"{path}: dataset {name!r} has non-finite values; rerun `soc {producer}`")
        if arr.ndim != len(symbols):
            raise ArtifactError(f"{path}: dataset {name!r} has {arr.ndim} dimensions, expected {len(symbols)}")
        for sym, n in zip(symbols, arr.shape):
            key, n_val = ("N", n - 1) if sym == "N1" else (sym, n)
            seen, where = sizes.setdefault(key, (n_val, name))
            if seen != n_val:
                raise ArtifactError(
                    f"{path}: datasets {where!r} {data[where].shape} and {name!r} {arr.shape} disagree on "
                    f"{key} ({seen} vs {n_val}); rerun `soc {producer}`"
                )


def read_artifact(path: str | Path, kind: str, *, stage_hint: str | None = None) -> Artifact:
    """Read and validate an artifact of ``kind``.

    Raises
    ------
    ArtifactError
        Missing, not HDF5, truncated, of another kind or schema version, or missing datasets.
    """
    path = Path(path)
    producer = stage_hint or STAGE_OF[kind]
    if not path.exists():
        raise ArtifactError(f"{path}: not found; run `soc {producer}` first")
    if not path.is_file():
        raise ArtifactError(f"{path}: is not a file")
    try:
        fh = h5py.File(path, "r")
    except OSError:
        raise ArtifactError(f"{path}: not a readable HDF5 file (truncated or corrupt); rerun `soc {producer}`") from None
    try:
        with fh:
            attrs = {k: _decode(v) for k, v in fh.attrs.items()}
            schema = attrs.get("schema")
            if schema != SCHEMAS[kind]:
                if isinstance(schema, str) and schema.rsplit("/", 1)[0] == f"soc/{kind}":
                    raise ArtifactError(f"{path}: schema {schema!r} is not supported (expected {SCHEMAS[kind]!r}); rerun `soc {producer}`")
                raise ArtifactError(f"{path}: expected a {kind} artifact (schema {SCHEMAS[kind]!r}), found schema {schema!r}")
            for name, dims in DATASETS[kind].items():
                if name not in fh:
                    raise ArtifactError(f"{path}: dataset {name!r} is missing; rerun `soc {producer}`")
                found = _decode(fh[name].attrs.get("dims"))
                if found != dims:
                    raise ArtifactError(f"{path}: dataset {name!r} has dims {found!r}, expected {dims!r}")
            data = _read_group(fh)
        _check_contents(path, kind, data)
    except ArtifactError:
        raise
    except (OSError, KeyError, ValueError) as err:
        raise ArtifactError(f"{path}: cannot be read ({err}); rerun `soc {producer}`") from None
    try:
        attrs["upstream_sha256"] = json.loads(attrs.get("upstream_sha256", "{}"))
    except (TypeError, json.JSONDecodeError):
        raise ArtifactError(f"{path}: attribute upstream_sha256 is not valid JSON") from None
    for key in ("config_yaml", "config_sha256"):
        if not isinstance(attrs.get(key), str):
            raise ArtifactError(f"{path}: provenance attribute {key!r} is missing")
    return Artifact(path, kind, data, attrs)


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
