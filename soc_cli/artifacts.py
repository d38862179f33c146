"""HDF5 artifacts: schemas, provenance, checksums, in-memory builds, validating reads.

The only module that imports h5py. Every artifact carries root attributes ``schema``,
``soc_version``, ``created``, ``config_yaml`` (resolved config), ``config_sha256`` (hash of the
config sections that feed its stage), ``upstream_sha256`` (JSON: file hash of each upstream
artifact, of the bytes the stage read), ``model_sha256`` (JSON: the model's code, file -> sha256,
or the built-in's soc version) and ``seed``; every dataset carries a ``dims`` attribute (e.g.
``"time,state"``) and a ``sha256`` of its bytes (root attribute ``dataset_checksums``), verified
whenever the dataset is read whole.

An artifact is built in memory (HDF5's core driver, no backing store) and its bytes written by
:mod:`soc_cli.rundir`: the digest recorded downstream is the digest of exactly what was
published, and a full disk is an ``OSError`` in Python, never inside HDF5's C code.

Reads validate before they use: no links, no external or virtual storage, numeric dtypes,
storage that holds what the shape claims, a bound on the bytes read (:data:`READ_BUDGET`),
shapes that agree with each other, finite values, attributes of the right types, checksums.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import tempfile
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Collection, Mapping

import h5py
import numpy as np

from ._version import __version__
from .errors import ArtifactError
from .facts import BY_KIND, EVALUATION_DATASETS, EVALUATION_GROUP, SCHEMA_VERSION, Dataset
from .rundir import TMP_MARK as _TMP_MARK, Aside, beside, cause, clean_temporaries, write_bytes_atomic

__all__ = [
    "Provenance", "Artifact", "Header", "LazyArray", "build_artifact", "build_artifact_file", "artifact_nbytes", "SpillFile",
    "write_artifact", "read_artifact",
    "read_header", "load_artifact", "file_sha256", "write_text_atomic", "write_bytes_atomic", "clean_temporaries",
    "schema_of", "kind_of_schema", "newer_schema", "READ_BUDGET", "verify_artifact", "read_h5_arrays",
]

CHECKSUMS = "sha256"     # the root attribute dataset_checksums: every dataset has a sha256 attribute


def _physical_memory() -> int:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 8 * 2**30


# The most bytes one read may load into memory: half the machine's memory (a dataset claiming more,
# e.g. a sparse 32 GiB one, is refused before anything is read).
READ_BUDGET = _physical_memory() // 2
_MAX_OBJECTS = 10_000
_MAX_DEPTH = 2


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
    model_sha256: Mapping[str, str] | None = None
    # the files the config's sections name (facts.SECTION_FILES): section -> file -> sha256
    files_sha256: Mapping[str, Mapping[str, str]] | None = None


@dataclass
class Artifact:
    """A validated artifact read into memory.

    ``sha256`` is the hash of the file's bytes as this read saw them (hashed through the same
    open file the datasets were read from).
    """

    path: Path
    kind: str
    data: dict[str, Any]          # dataset name -> array; group name -> dict of arrays
    attrs: dict[str, Any]         # root attributes (provenance decoded)
    sha256: str = ""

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
    with open(path, "rb") as fh:
        return _hash_open(fh)


def _hash_open(fh) -> str:
    h = hashlib.sha256()
    fh.seek(0)
    for block in iter(lambda: fh.read(1 << 20), b""):
        h.update(block)
    fh.seek(0)
    return h.hexdigest()


def _read_dataset(ds: h5py.Dataset) -> np.ndarray:
    """``ds[()]``; a large float64 dataset read into an array whose pages are first faulted in
    on two threads (the read itself is one thread's: at 10^6 states nominal.h5's x is 0.5 GB of
    fresh pages, faulted at 0.5-1.5 GB/s by one thread on this 2-core VM, twice that by two).
    numerics.buffers.fresh does the same on the numerics' threads; artifacts sits below them."""
    if ds.dtype != np.float64 or ds.size == 0 or ds.size * 8 < _FAULT_ASIDE_BYTES or ds.chunks is not None:
        return ds[()]
    out = np.empty(ds.shape)
    pages = out.reshape(-1)
    half = pages.size // 2
    beside(lambda: np.copyto(pages[:half], 0.0), lambda: np.copyto(pages[half:], 0.0))   # copyto frees the GIL
    ds.read_direct(out)
    return out


_FAULT_ASIDE_BYTES = 64 * 2**20


def _hash_fd(fd: int) -> str:
    """sha256 of an open file's bytes, read with ``os.pread`` (the file's offset untouched)."""
    h = hashlib.sha256()
    offset = 0
    while True:
        block = os.pread(fd, 1 << 22, offset)
        if not block:
            return h.hexdigest()
        h.update(block)
        offset += len(block)


# An artifact at least this large is hashed on a second thread while its datasets are read
# (at 10^6 states nominal.h5 is 1.5 GB: ~1 s of sha256 and ~1 s of reading).
_HASH_ASIDE_BYTES = 64 * 2**20


def _array_sha256(array: np.ndarray) -> str:
    flat = np.ascontiguousarray(array).reshape(-1)
    return hashlib.sha256(flat.view(np.uint8) if flat.size else b"").hexdigest()


def _stored(array: Any) -> np.ndarray:
    array = np.asarray(array)
    if array.dtype.kind == "f":
        array = array.astype(np.float64, copy=False)
    return array


def _nbytes(items: Mapping[str, Any]) -> int:
    total = 0
    for value in items.values():
        if isinstance(value, Mapping):
            total += _nbytes(value)
        elif isinstance(value[0], (h5py.Dataset, LazyArray)):     # on disk: not read to be measured
            total += int(np.prod(value[0].shape, dtype=np.int64)) * 8
        else:
            total += _stored(value[0]).nbytes
    return total


def _write_group(group: h5py.Group, items: Mapping[str, Any]) -> None:
    for name, value in items.items():
        if isinstance(value, Mapping):
            _write_group(group.require_group(name), value)   # a spill file adopted may have it
            continue
        array, dims = value
        if _in_place(array, group, name):       # an adopted SpillFile's own dataset: written already
            if array.attrs.get("dims") != dims:
                raise ValueError(f"dims {dims!r} do not match the spilled dataset {array.name!r}")
            continue
        if isinstance(array, (h5py.Dataset, LazyArray)) and array.ndim:
            _copy_rows(group, name, array, dims)
            continue
        array = _stored(array)
        if len(dims.split(",")) != array.ndim:
            raise ValueError(f"dims {dims!r} do not match the {array.ndim}-d dataset {name!r}")
        if array.nbytes >= _HASH_ASIDE_BYTES:
            # the checksum on a second thread while HDF5 writes the same (unchanging) array, as
            # SpillFile.put does: at 10^6 states nominal.h5's three 0.5 GB datasets, ~1 s of sha256
            ds, digest = beside(lambda: group.create_dataset(name, data=array), lambda: _array_sha256(array))
        else:
            ds, digest = group.create_dataset(name, data=array), _array_sha256(array)
        ds.attrs["dims"] = dims
        ds.attrs["sha256"] = digest


# Bytes per block when a dataset already on disk (a SpillFile's) is copied into an artifact.
_COPY_BYTES = 32 * 2**20


def _copy_rows(group: h5py.Group, name: str, source: Any, dims: str) -> None:
    """A dataset on disk copied into ``group`` a block of rows at a time (never whole in memory):
    the same stored array and the same checksum (the hash of its bytes in order) as if it had
    been given in memory."""
    shape = tuple(source.shape)
    dtype = np.dtype(np.float64) if np.dtype(source.dtype).kind == "f" else np.dtype(source.dtype)
    if len(dims.split(",")) != len(shape):
        raise ValueError(f"dims {dims!r} do not match the {len(shape)}-d dataset {name!r}")
    ds = group.create_dataset(name, shape=shape, dtype=dtype)
    digest = hashlib.sha256()
    rows = max(1, _COPY_BYTES // max(1, int(np.prod(shape[1:], dtype=np.int64)) * dtype.itemsize))
    for lo in range(0, shape[0], rows):
        block = np.ascontiguousarray(source[lo:lo + rows], dtype=dtype)
        ds[lo:lo + block.shape[0]] = block
        digest.update(block.reshape(-1).view(np.uint8))
    ds.attrs["dims"] = dims
    ds.attrs["sha256"] = digest.hexdigest()


def _fill(fh: h5py.File, kind: str, datasets: Mapping[str, Any], attrs: Mapping[str, Any],
          provenance: Provenance) -> None:
    fh.attrs["schema"] = BY_KIND[kind].schema
    fh.attrs["soc_version"] = __version__
    fh.attrs["created"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    fh.attrs["config_yaml"] = provenance.config_yaml
    fh.attrs["config_sha256"] = provenance.config_sha256
    fh.attrs["upstream_sha256"] = json.dumps(dict(provenance.upstream_sha256), sort_keys=True)
    if provenance.model_sha256 is not None:
        fh.attrs["model_sha256"] = json.dumps(dict(provenance.model_sha256), sort_keys=True)
    if provenance.files_sha256:
        fh.attrs["files_sha256"] = json.dumps({k: dict(v) for k, v in provenance.files_sha256.items()},
                                              sort_keys=True)
    if provenance.seed is not None:
        fh.attrs["seed"] = int(provenance.seed)
    if provenance.overrides:
        fh.attrs["overrides"] = json.dumps(dict(provenance.overrides), sort_keys=True)
    if provenance.forced:
        fh.attrs["forced"] = json.dumps(list(provenance.forced))
    if provenance.environment:
        fh.attrs["environment"] = json.dumps(dict(provenance.environment), sort_keys=True)
    fh.attrs["dataset_checksums"] = CHECKSUMS
    for key, value in attrs.items():
        fh.attrs[key] = value
    _write_group(fh, datasets)


def build_artifact(kind: str, datasets: Mapping[str, Any], attrs: Mapping[str, Any],
                   provenance: Provenance) -> bytes:
    """The bytes of an artifact, built in memory.

    Parameters
    ----------
    kind : an artifact kind of :data:`soc_cli.facts.STAGES` (``nominal``, ``rom``, ...)
    datasets : mapping name -> ``(array, dims)`` or name -> mapping (an HDF5 group); an array
        may be a dataset already on disk (:class:`SpillFile`), copied a block of rows at a time
    attrs : extra root attributes (numbers, strings, bools)
    provenance : Provenance
    """
    size = _nbytes(datasets) + (1 << 20)
    with h5py.File(f"soc-{kind}-{uuid.uuid4().hex}.h5", "w", driver="core", backing_store=False,
                   block_size=size, track_order=True) as fh:
        _fill(fh, kind, datasets, attrs, provenance)
        fh.flush()
        return fh.id.get_file_image()


def build_artifact_file(path: str | Path, kind: str, datasets: Mapping[str, Any], attrs: Mapping[str, Any],
                        provenance: Provenance) -> Path:
    """:func:`build_artifact` written straight into a new file at ``path`` (a staging path: not
    atomic by itself), never whole in memory: a stage's artifact of several GB costs no more
    memory than its arrays (the in-memory image and its bytes were two more copies).

    When every dataset on disk is a :class:`SpillFile`'s own, stored under the name it has in
    the artifact, that file becomes the artifact: the rest is written into it and it is moved to
    ``path`` (its GBs written once, not spilled and then copied)."""
    path = Path(path)
    spill = _adoptable(datasets)
    if spill is not None:
        _room_for(path, artifact_nbytes(datasets) - spill.nbytes + (1 << 20))
        _fill(spill.fh, kind, datasets, attrs, provenance)
        spill.move_to(path)
        return path
    _room_for(path, artifact_nbytes(datasets) + (1 << 20))
    with h5py.File(path, "w", track_order=True) as fh:
        _fill(fh, kind, datasets, attrs, provenance)
    return path


def _on_disk(items: Mapping[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    """``(name in the artifact, dataset)`` of every dataset of ``items`` already on disk."""
    found = []
    for name, value in items.items():
        if isinstance(value, Mapping):
            found += _on_disk(value, f"{prefix}/{name}")
        elif isinstance(value[0], (h5py.Dataset, LazyArray)):
            found.append((f"{prefix}/{name}", value[0]))
    return found


def _adoptable(datasets: Mapping[str, Any]) -> "SpillFile | None":
    """The SpillFile that can become this artifact: the one every dataset on disk belongs to,
    each under its own name in the artifact; None when there is no such file."""
    found = _on_disk(datasets)
    if not found:
        return None
    spill = _SPILLS.get(_file_key(found[0][1]))
    if spill is None or not all(isinstance(ds, h5py.Dataset) and ds.id.valid and _file_key(ds) == spill.key
                                and ds.name == name for name, ds in found):
        return None
    return spill


def _in_place(array: Any, group: h5py.Group, name: str) -> bool:
    """``array`` is the dataset ``group/name`` of the file being filled (an adopted spill's)."""
    return (isinstance(array, h5py.Dataset) and array.id.valid and _file_key(array) == _file_key(group)
            and array.name == f"{group.name.rstrip('/')}/{name}")


def _file_key(obj: Any) -> str:
    """Which HDF5 file an object belongs to (the file's name)."""
    return obj.file.filename


def artifact_nbytes(datasets: Mapping[str, Any]) -> int:
    """The bytes of an artifact's datasets (its file is this plus about a kilobyte per dataset)."""
    return _nbytes(datasets)


def _room_for(path: Path, size: int) -> None:
    """Refuse (OSError ENOSPC / EFBIG) a file of ``size`` bytes that the disk or the process's
    file-size limit cannot take, before HDF5 writes any of it: HDF5 handles a write that fails
    halfway badly (errors at every close, at worst a crash), where the in-memory build fails
    cleanly in one write."""
    import errno
    import resource

    limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    if limit != resource.RLIM_INFINITY and size > limit:
        raise OSError(errno.EFBIG, os.strerror(errno.EFBIG), str(path))
    st = os.statvfs(path.parent)
    if size > st.f_bavail * st.f_frsize:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))


class SpillFile:
    """Arrays parked on disk until an artifact is built from them (:func:`build_artifact_file`),
    so a stage need not hold all its state-sized results at once (evaluate at 10^6 states).

    The file is made in ``directory`` (the run directory) under a temporary's name: a dead
    writer's is cleaned with the others, and :meth:`discard` removes it (the stage that made it
    calls that when it ends, published or not: ``StageContext.spill_file``). Each dataset is written with its ``dims``
    and ``sha256`` as the artifact's are: when an artifact's datasets on disk are all this file's,
    under their own names, the file itself becomes the artifact (:func:`build_artifact_file`).
    """

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)
        try:
            fd, name = tempfile.mkstemp(prefix=".spill.h5" + _TMP_MARK, dir=directory)
        except OSError as err:
            raise self._refused(err) from None
        os.close(fd)
        self.path = Path(name)
        try:
            self.fh = h5py.File(name, "w", track_order=True)
        except BaseException:
            self.path.unlink(missing_ok=True)
            raise
        self.key = self.fh.filename
        self.nbytes = 0
        _SPILLS[self.key] = self

    def _refused(self, err: OSError) -> ArtifactError:
        return ArtifactError(f"{self.directory}: cannot hold the stage's state-sized results on disk "
                             f"({cause(err)}); nothing was replaced")

    def _room(self, nbytes: int) -> None:
        """Refuse (the usual one line) a dataset the disk cannot take, before HDF5 writes any of it."""
        try:
            _room_for(self.path, nbytes + (1 << 20))
        except OSError as err:
            raise self._refused(err) from None

    def put(self, name: str, array: np.ndarray, dims: str) -> h5py.Dataset:
        """``array`` (float64) on disk as dataset ``name``; the dataset to give
        :func:`build_artifact_file`. A disk without room for it is refused (ArtifactError)
        before HDF5 writes any of it."""
        array = _stored(array)
        self._room(array.nbytes)
        # the checksum on a second thread while HDF5 writes the same (unchanging) array: at 10^6
        # states ~0.5 GB a dataset, ~1 s of write and 0.3 s of sha256 apiece
        ds, digest = beside(lambda: self.fh.create_dataset(name, data=array), lambda: _array_sha256(array))
        ds.attrs["dims"] = dims
        ds.attrs["sha256"] = digest
        self.nbytes += array.nbytes
        return ds

    def put_sum(self, name: str, a: np.ndarray, b: np.ndarray, dims: str) -> h5py.Dataset:
        """``a + b`` (two float64 arrays of one shape) on disk, made a block of rows at a time
        (the same values as the sum made whole)."""
        self._room(a.nbytes)
        ds = self.fh.create_dataset(name, shape=a.shape, dtype=np.float64)
        digest = hashlib.sha256()
        rows = max(1, _COPY_BYTES // max(1, a[0].nbytes if a.ndim > 1 else 8))
        # two blocks' pages, used in turn: a block is hashed on a second thread while HDF5
        # writes it, and the next is made in the other buffer meanwhile
        buffers = [np.empty((min(rows, a.shape[0]),) + a.shape[1:]) for _ in range(2 if a.shape[0] > rows else 1)]
        hashing = None
        for i, lo in enumerate(range(0, a.shape[0], rows)):
            out = buffers[i % len(buffers)][:min(rows, a.shape[0] - lo)]
            block = np.add(a[lo:lo + rows], b[lo:lo + rows], out=out, dtype=np.float64)
            if hashing is not None:
                hashing.result()            # the blocks' hashes in order (and that buffer free again)
            hashing = Aside(lambda block=block: digest.update(block.reshape(-1).view(np.uint8)))
            try:
                ds[lo:lo + rows] = block
            except BaseException:
                hashing.join()
                raise
        if hashing is not None:
            hashing.result()
        ds.attrs["dims"] = dims
        ds.attrs["sha256"] = digest.hexdigest()
        self.nbytes += a.nbytes
        return ds

    def move_to(self, path: Path) -> None:
        """Close the file and move it to ``path`` (on the same file system: a staging path in
        the run directory)."""
        self.fh.close()
        os.replace(self.path, path)
        _SPILLS.pop(self.key, None)

    def discard(self) -> None:
        """Close and remove the file (nothing if it became an artifact)."""
        _SPILLS.pop(self.key, None)
        try:
            self.fh.close()
        except Exception:  # noqa: BLE001 - an HDF5 error at close of a file being thrown away
            pass
        self.path.unlink(missing_ok=True)


_SPILLS: dict[str, SpillFile] = {}   # this process's spill files not yet adopted nor discarded


def write_artifact(path: str | Path, kind: str, datasets: Mapping[str, Any], attrs: Mapping[str, Any],
                   provenance: Provenance) -> Path:
    """Build an artifact (:func:`build_artifact`) and write it atomically at ``path`` (one file;
    the stages publish theirs through :class:`soc_cli.rundir.Publication`)."""
    return write_bytes_atomic(path, build_artifact(kind, datasets, attrs, provenance))


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write a text file atomically (same temporary-rename protocol as the artifacts)."""
    return write_bytes_atomic(path, text.encode())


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


_TYPES = {
    "number": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
    "int": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "bool": lambda v: isinstance(v, bool),
    "str": lambda v: isinstance(v, str),
    "json": lambda v: isinstance(v, str),
}


def _rerun(kind: str) -> str:
    return f"rerun `{BY_KIND[kind].command}`"


def _survey(path: Path, kind: str, fh: h5py.File) -> dict[str, h5py.Dataset]:
    """Every dataset of the file by its path, refusing what soc never writes: links (soft or
    external), external or virtual storage, non-numeric dtypes, storage that does not hold what
    the shape claims (a sparse or unallocated dataset), deep nesting, too many objects."""
    found: dict[str, h5py.Dataset] = {}
    rerun = _rerun(kind)

    def walk(group: h5py.Group, prefix: str, depth: int) -> None:
        for name in group:
            full = prefix + name
            link = group.get(name, getlink=True)
            if isinstance(link, h5py.ExternalLink):
                raise ArtifactError(f"{path}: {full!r} is an external link (to {link.filename}:{link.path}); soc "
                                    f"artifacts hold their own data; {rerun}")
            if isinstance(link, h5py.SoftLink):
                raise ArtifactError(f"{path}: {full!r} is a soft link (to {link.path}); soc artifacts hold no links; "
                                    f"{rerun}")
            obj = group.get(name)
            if isinstance(obj, h5py.Group):
                if depth >= _MAX_DEPTH:
                    raise ArtifactError(f"{path}: group {full!r} is nested deeper than soc writes; {rerun}")
                walk(obj, full + "/", depth + 1)
                continue
            if not isinstance(obj, h5py.Dataset):
                raise ArtifactError(f"{path}: {full!r} is neither a dataset nor a group; {rerun}")
            if obj.is_virtual:
                raise ArtifactError(f"{path}: dataset {full!r} is virtual (its data lives in other files); {rerun}")
            if obj.external:
                where = ", ".join(str(e[0]) for e in obj.external)
                raise ArtifactError(f"{path}: dataset {full!r} keeps its bytes outside the file (external "
                                    f"storage: {where}); soc artifacts hold their own data; {rerun}")
            if obj.shape is None:
                raise ArtifactError(f"{path}: dataset {full!r} has no shape (a null dataspace); {rerun}")
            if obj.dtype.kind not in "fiub":
                raise ArtifactError(f"{path}: dataset {full!r} is not numeric (dtype {obj.dtype}); {rerun}")
            nbytes = _claimed(obj)
            if nbytes and obj.compression is None and obj.id.get_storage_size() < nbytes:
                raise ArtifactError(f"{path}: dataset {full!r} claims {_size(nbytes)} ({obj.shape} x "
                                    f"{obj.dtype.itemsize} bytes) but the file stores only "
                                    f"{_size(obj.id.get_storage_size())} of it; {rerun}")
            found[full] = obj
            if len(found) > _MAX_OBJECTS:
                raise ArtifactError(f"{path}: more than {_MAX_OBJECTS} datasets; {rerun}")

    walk(fh, "", 0)
    return found


def _claimed(ds: h5py.Dataset) -> int:
    n = 1
    for d in ds.shape:
        n *= int(d)
    return n * ds.dtype.itemsize


def _size(nbytes: int) -> str:
    for unit, scale in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if nbytes >= scale:
            return f"{nbytes / scale:.1f} {unit}"
    return f"{nbytes} bytes"


def _specs(kind: str, names: list[str]) -> dict[str, Dataset]:
    """The schema of each dataset present: the required ones, and evaluation.h5's optional ones."""
    specs = dict(BY_KIND[kind].datasets)
    specs.update({n: spec for n, spec in BY_KIND[kind].optional.items() if n in names})
    if kind == "evaluation":
        for name in names:
            group, _, leaf = name.rpartition("/")
            if not group and name in EVALUATION_DATASETS:
                specs[name] = EVALUATION_DATASETS[name]
            elif group and "/" not in group and leaf in EVALUATION_GROUP:
                specs[name] = EVALUATION_GROUP[leaf]
    return specs


def _check_shapes(path: Path, kind: str, shapes: Mapping[str, tuple[int, ...]], attrs: Mapping[str, Any]) -> None:
    """Dimensions that agree with each other across the datasets (from the shapes alone)."""
    facts = BY_KIND[kind]
    sizes: dict[str, tuple[int, str]] = {}
    if kind == "evaluation" and isinstance(attrs.get("runs"), int):
        sizes["runs"] = (attrs["runs"], "attribute runs")
    for name, spec in _specs(kind, list(shapes)).items():
        shape = shapes[name]
        if len(shape) != len(spec.shape):
            raise ArtifactError(f"{path}: dataset {name!r} has {len(shape)} dimensions, expected {len(spec.shape)} "
                                f"({spec.dims}); {_rerun(kind)}")
        for sym, n in zip(spec.shape, shape):
            key, n_val = ("N", n - 1) if sym == "N1" else (sym, n)
            seen, where = sizes.setdefault(key, (n_val, name))
            if seen == n_val:
                continue
            if where.startswith("attribute"):
                raise ArtifactError(f"{path}: dataset {name!r} {shape} holds {n_val} runs, the {where} says {seen}; "
                                    f"{_rerun(kind)}")
            raise ArtifactError(f"{path}: datasets {where!r} {shapes[where]} and {name!r} {shape} disagree on "
                                f"{key} ({seen} vs {n_val}); rerun `{facts.command}`")


def _check_values(path: Path, kind: str, flat: Mapping[str, np.ndarray]) -> None:
    """Finite values in the schema's datasets, and values in range where a dataset is an index."""
    for name in BY_KIND[kind].datasets:
        arr = flat.get(name)
        if isinstance(arr, np.ndarray) and arr.dtype.kind == "f" and not _finite(arr):
            raise ArtifactError(f"{path}: dataset {name!r} has non-finite values; {_rerun(kind)}")
    if kind == "rom" and isinstance(flat.get("order"), np.ndarray) and isinstance(flat.get("A"), np.ndarray):
        order, r = flat["order"], flat["A"].shape[1]
        if order.dtype.kind == "f" and not np.array_equal(order, np.round(order)):
            raise ArtifactError(f"{path}: dataset 'order' holds non-integers; {_rerun(kind)}")
        if order.size and (order.min() < 0 or order.max() > r):
            raise ArtifactError(f"{path}: dataset 'order' has values in [{order.min():.6g}, {order.max():.6g}], "
                                f"outside [0, r = {r}] (the ROM's dimension); {_rerun(kind)}")


def _finite(arr: np.ndarray) -> bool:
    """``np.isfinite(arr).all()``, a large array block by block into one small boolean buffer
    (the whole array's boolean temporary is fresh pages: at 10^6 states nominal.h5's x alone
    is 0.5 GB, its temporary 61 MB)."""
    if arr.size <= _FINITE_BLOCK or not arr.flags.c_contiguous:
        return bool(np.isfinite(arr).all())
    flat = arr.reshape(-1)
    ok = np.empty(_FINITE_BLOCK, dtype=bool)
    for lo in range(0, flat.size, _FINITE_BLOCK):
        part = flat[lo:lo + _FINITE_BLOCK]
        if not np.isfinite(part, out=ok[:part.size]).all():
            return False
    return True


_FINITE_BLOCK = 1 << 18     # elements


def _check_attributes(path: Path, kind: str, attrs: Mapping[str, Any]) -> None:
    for key, spec in BY_KIND[kind].attributes.items():
        if key not in attrs:
            if spec.required:
                raise ArtifactError(f"{path}: attribute {key!r} is missing; {_rerun(kind)}")
            continue
        value = attrs[key]
        if not _TYPES[spec.type](value):
            raise ArtifactError(f"{path}: attribute {key!r} should be {'a' if spec.type != 'int' else 'an'} "
                                f"{spec.type}, found {type(value).__name__} {_short(value)}; {_rerun(kind)}")
        if spec.type == "json":
            try:
                json.loads(value)
            except ValueError:
                raise ArtifactError(f"{path}: attribute {key!r} is not valid JSON; {_rerun(kind)}") from None


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _verify(path: Path, kind: str, ds: h5py.Dataset, name: str, array: np.ndarray, checksums: bool) -> None:
    expected = _decode(ds.attrs.get("sha256"))
    if expected is None:
        if checksums:
            raise ArtifactError(f"{path}: dataset {name!r} has no checksum, though soc gave every dataset one: it "
                                f"was rewritten after soc wrote the file; {_rerun(kind)}")
        return      # an artifact made before checksums: not recorded
    if _array_sha256(array) != expected:
        raise ArtifactError(f"{path}: dataset {name!r} does not match its checksum (sha256): the file was damaged "
                            f"or edited after soc wrote it; {_rerun(kind)}")


def _nest(flat: Mapping[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, value in flat.items():
        group, _, leaf = name.rpartition("/")
        target = out
        for part in group.split("/") if group else []:
            target = target.setdefault(part, {})
        target[leaf] = value
    return out


def _empty_groups(fh: h5py.File, out: dict[str, Any]) -> None:
    for name, item in fh.items():
        if isinstance(item, h5py.Group):
            out.setdefault(name, {})


@dataclass(frozen=True)
class Header:
    """An artifact's provenance, read without its datasets (cheap at any size).

    ``overrides``: the command-line overrides it was made with (dotted key -> value);
    ``forced``: the stale upstream artifacts a ``--force`` run accepted; ``model_code``: the
    model's code it was made with (file -> sha256), None where not recorded; ``files``: the
    files its config's sections named (section -> file -> sha256).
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
    def model_code(self) -> dict[str, str] | None:
        return self.attrs.get("model_sha256")

    @property
    def files(self) -> dict[str, dict[str, str]]:
        """The files its config's sections named (section -> file -> sha256); {} where none."""
        return self.attrs.get("files_sha256", {})

    @property
    def seed(self) -> int | None:
        seed = self.attrs.get("seed")
        return None if seed is None or seed < 0 else int(seed)


def _not_found(path: Path, kind: str) -> ArtifactError:
    return ArtifactError(f"{path}: not found; run `{BY_KIND[kind].command}` first (or `soc run`)")


def _h5(path: Path, kind: str, fileobj=None):
    try:
        return h5py.File(fileobj if fileobj is not None else path, "r")
    except (OSError, ValueError):
        raise ArtifactError(f"{path}: not a readable HDF5 file (truncated or corrupt); {_rerun(kind)}") from None


def _check_file(path: Path, kind: str) -> None:
    if not path.exists():
        raise _not_found(path, kind)
    if not path.is_file():
        raise ArtifactError(f"{path}: is not a file")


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
    expected = {"upstream_sha256": dict, "overrides": dict, "forced": list, "environment": dict}
    for key, typ in expected.items():
        if not isinstance(attrs[key], typ):
            raise ArtifactError(f"{path}: attribute {key} should be a JSON {typ.__name__}; rerun `{facts.command}`")
    if "model_sha256" in attrs:
        try:
            code = json.loads(attrs["model_sha256"])
        except (TypeError, json.JSONDecodeError):
            code = None
        if not isinstance(code, dict):
            raise ArtifactError(f"{path}: attribute model_sha256 is not a JSON mapping; rerun `{facts.command}`")
        attrs["model_sha256"] = {str(k): str(v) for k, v in code.items()}
    if "files_sha256" in attrs:
        try:
            files = json.loads(attrs["files_sha256"])
        except (TypeError, json.JSONDecodeError):
            files = None
        if not isinstance(files, dict) or not all(isinstance(v, dict) for v in files.values()):
            raise ArtifactError(f"{path}: attribute files_sha256 is not a JSON mapping of mappings; "
                                f"rerun `{facts.command}`")
        attrs["files_sha256"] = {str(k): {str(n): str(h) for n, h in v.items()} for k, v in files.items()}
    for key in ("config_yaml", "config_sha256"):
        if not isinstance(attrs.get(key), str):
            raise ArtifactError(f"{path}: provenance attribute {key!r} is missing; rerun `{facts.command}`")
    _check_attributes(path, kind, attrs)
    return attrs


def _check_datasets(path: Path, kind: str, fh) -> None:
    facts = BY_KIND[kind]
    present = {n: spec for n, spec in facts.optional.items() if n in fh}
    for name, spec in {**facts.datasets, **present}.items():
        if name not in fh:
            raise ArtifactError(f"{path}: dataset {name!r} is missing; rerun `{facts.command}`")
        if not isinstance(fh.get(name), h5py.Dataset):
            raise ArtifactError(f"{path}: {name!r} is not a dataset; rerun `{facts.command}`")
        found = _decode(fh[name].attrs.get("dims"))
        if found != spec.dims:
            raise ArtifactError(f"{path}: dataset {name!r} has dims {found!r}, expected {spec.dims!r}")


def _read_open(path: Path, kind: str, fh: h5py.File, data: bool, lazy_bytes: int | None,
               budget: int, verify: bool | Callable[[], bool] = True,
               on_disk: Collection[str] = ()) -> tuple[dict[str, Any], dict[str, Any]]:
    attrs = _attrs(path, kind, fh)
    _check_datasets(path, kind, fh)
    found = _survey(path, kind, fh)
    _check_shapes(path, kind, {name: ds.shape for name, ds in found.items()}, attrs)
    if not data:
        return attrs, {}
    lazy = {name for name, ds in found.items()
            if name in on_disk or (lazy_bytes is not None and _claimed(ds) > lazy_bytes)}
    total = sum(_claimed(ds) for name, ds in found.items() if name not in lazy)
    if total > budget:
        biggest = max((n for n in found if n not in lazy), key=lambda n: _claimed(found[n]))
        raise ArtifactError(f"{path}: reading it would load {_size(total)} (dataset {biggest!r} alone "
                            f"{found[biggest].shape} = {_size(_claimed(found[biggest]))}), more than the "
                            f"{_size(budget)} soc allows a read (half this machine's memory); {_rerun(kind)}")
    checksums = attrs.get("dataset_checksums") == CHECKSUMS
    flat: dict[str, Any] = {}
    for name, ds in found.items():
        if name in lazy:
            flat[name] = LazyArray(path, "/" + name, ds.shape, ds.dtype)
            continue
        flat[name] = _read_dataset(ds)
    _check_values(path, kind, flat)
    if callable(verify):     # known only now (the file's hash, made meanwhile: _read)
        verify = verify()
    for name, ds in found.items():
        if verify and name not in lazy:
            _verify(path, kind, ds, name, np.asarray(flat[name]), checksums)
    out = _nest(flat)
    _empty_groups(fh, out)
    return attrs, out


def _read(path: Path, kind: str, data: bool, lazy_bytes: int | None, budget: int | None = None,
          published: str | None = None, on_disk: Collection[str] = (),
          hashed: str | None = None) -> tuple[dict[str, Any], dict[str, Any], str]:
    """Root attributes (schema checked, provenance decoded), the datasets' structure checked and,
    with ``data``, the datasets (contents checked) and the hash of the bytes read. The datasets'
    checksums are verified unless the file's hash is ``published`` (the bytes soc published:
    their datasets are the ones it wrote). ``hashed``: the file's sha256 as its writer in this
    process just computed it (not hashed again, the datasets not verified)."""
    _check_file(path, kind)
    budget = READ_BUDGET if budget is None else budget
    try:
        if not data:
            with _h5(path, kind) as fh:
                attrs, datasets = _read_open(path, kind, fh, False, None, budget)
            return attrs, datasets, ""
        if hashed is not None:
            with _h5(path, kind) as fh:
                attrs, datasets = _read_open(path, kind, fh, True, lazy_bytes, budget, verify=False,
                                             on_disk=on_disk)
            return attrs, datasets, hashed
        with open(path, "rb") as raw:
            if os.fstat(raw.fileno()).st_size < _HASH_ASIDE_BYTES:
                sha = _hash_open(raw)
                with _h5(path, kind, raw) as fh:
                    attrs, datasets = _read_open(path, kind, fh, True, lazy_bytes, budget, verify=sha != published,
                                                 on_disk=on_disk)
                return attrs, datasets, sha
            # a large file's sha256 on a second thread while HDF5 reads its datasets from the
            # same open file (os.pread: the offset h5py moves is not touched); whether their
            # checksums are verified waits for it
            hashing = Aside(lambda: _hash_fd(raw.fileno()))
            try:
                with _h5(path, kind, raw) as fh:
                    attrs, datasets = _read_open(path, kind, fh, True, lazy_bytes, budget,
                                                 verify=lambda: hashing.result() != published, on_disk=on_disk)
            finally:
                hashing.join()
            return attrs, datasets, hashing.result()
    except ArtifactError:
        raise
    except (OSError, KeyError, ValueError, TypeError, RuntimeError) as err:
        raise ArtifactError(f"{path}: cannot be read ({err}); {_rerun(kind)}") from None


def read_header(path: str | Path, kind: str) -> Header:
    """An artifact's schema-checked provenance, without reading its datasets' values (their
    presence, dims, dtypes, storage and shapes are checked).

    Raises
    ------
    ArtifactError
        Missing, not HDF5, of another kind or schema version, or without provenance.
    """
    path = Path(path)
    attrs, _, _ = _read(path, kind, data=False, lazy_bytes=None)
    return Header(path, kind, attrs)


def read_artifact(path: str | Path, kind: str, lazy_bytes: int | None = None, budget: int | None = None,
                  published: str | None = None, on_disk: Collection[str] = (), hashed: str | None = None) -> Artifact:
    """Read and validate an artifact of ``kind``.

    ``lazy_bytes``: datasets larger than this stay on disk as :class:`LazyArray` (their
    contents are then not checked for finiteness nor against their checksum). None reads
    everything. ``budget``: the most bytes the read may load (default :data:`READ_BUDGET`).
    ``published``: the sha256 the run directory's manifest records for the file; when the bytes
    read have it, the per-dataset checksums (which it covers) are not computed again.
    ``on_disk``: datasets (by path) left on disk as :class:`LazyArray` whatever their size (a
    reader that does not need them: evaluate and nominal.h5's belief at 10^6 states).
    ``hashed``: the file's sha256 as this process computed it over the bytes it just wrote (a
    stage's staged artifact, read back for its report): the file is not read to be hashed again
    and its datasets are not verified against their checksums (at 10^6 states a 4.9 GB read).
    ``""``: the same, its hash still being made beside the read (``Artifact.sha256`` is then "",
    unknown).

    Raises
    ------
    ArtifactError
        Missing, not HDF5, truncated, of another kind or schema version, missing or malformed
        datasets or attributes, too large, or a dataset that does not match its checksum.
    """
    path = Path(path)
    attrs, data, sha = _read(path, kind, data=True, lazy_bytes=lazy_bytes, budget=budget, published=published,
                             on_disk=on_disk, hashed=hashed)
    return Artifact(path, kind, data, attrs, sha)


def verify_artifact(path: str | Path, kind: str) -> str:
    """Read every dataset of an artifact and check it (:func:`read_artifact`); its sha256."""
    return read_artifact(path, kind).sha256


def newer_schema(path: str | Path, kind: str) -> str | None:
    """The schema of the file at ``path`` if it is a ``kind`` artifact of a newer schema version
    than this soc writes (so it must not be overwritten without --force), else None."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        schema = schema_of(path)
    except ArtifactError:
        return None
    prefix = f"soc/{kind}/"
    if isinstance(schema, str) and schema.startswith(prefix):
        try:
            return schema if int(schema[len(prefix):]) > SCHEMA_VERSION else None
        except ValueError:
            return None
    return None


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
    except (OSError, ValueError):
        raise ArtifactError(f"{path}: not a readable HDF5 file (truncated or corrupt)") from None
