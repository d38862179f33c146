"""Run directories: one writer at a time, whole sets published at once, leftovers repaired.

What a run directory guarantees (``docs/design.md``, "Artifacts and their provenance"):

One writer
    Every command that writes into a run directory holds an exclusive ``flock`` on
    ``<run-dir>/.soc.lock`` for as long as it runs (:func:`writer_lock`). The kernel releases it
    when the holder dies, whatever its PID namespace or host name; the file holds the holder's
    pid, host, command and start time, so a second writer exits at once with one line naming
    it (or waits for it, :func:`waiting`). The holder removes the file when it is done.
Whole sets
    A stage's outputs (evaluate: evaluation.h5, summary.json, report.md, figures/) are written
    into a private staging directory inside the run directory (:class:`Publication`), then
    published by renames: a journal naming every member and its sha256 is written (and fsynced)
    first, the renames follow, ``manifest.json`` (every published member of every set with its
    sha256) is written last. A writer killed between the renames leaves the journal, and the
    next writer finishes the publication before it does anything else (:func:`recover`).
    Readers (:func:`reading`) take a shared lock on ``.soc.publish`` (which a publication holds
    exclusively while it renames), so they never see a set half-published.
Temporaries
    Made with ``O_EXCL`` under random names in the target directory (``.<name>.tmp.<random>``),
    fsynced before the rename, the directory fsynced after it. Leftovers are removed only by a
    writer holding the exclusive lock: any temporary then is a dead writer's.

The environment's failures (a full disk, a read-only directory, a path component that is a
file) are :class:`~soc_cli.errors.ArtifactError` naming the path and the cause; nothing already
published is replaced and no temporary is left.
"""

from __future__ import annotations

import contextlib
import contextvars
import datetime as _dt
import errno
import fcntl
import hashlib
import json
import os
import shutil
import signal
import socket
import sys
import tempfile
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping

from .errors import ArtifactError

__all__ = ["LOCK_NAME", "PUBLISH_LOCK", "MANIFEST", "TMP_MARK", "writer_lock", "waiting", "reading", "recover",
           "Publication", "write_bytes_atomic", "published", "clean_temporaries", "cause", "kill_point",
           "check_target"]

LOCK_NAME = ".soc.lock"
PUBLISH_LOCK = ".soc.publish"
MANIFEST = "manifest.json"
TMP_MARK = ".tmp."
_STAGING = ".publish.tmp."
_JOURNAL = "journal.json"
_MANIFEST_FORMAT = 1
_KILL_ENV = "SOC_TEST_KILL_AT"

_wait: contextvars.ContextVar[bool] = contextvars.ContextVar("soc_lock_wait", default=False)


def kill_point(name: str) -> None:
    """SIGKILL this process at publish point ``name`` when ``SOC_TEST_KILL_AT`` names it (the
    crash tests' hook; inert otherwise)."""
    if os.environ.get(_KILL_ENV) == name:
        os.kill(os.getpid(), signal.SIGKILL)


def cause(err: OSError) -> str:
    """``No space left on device (ENOSPC)``: what an OSError says, for one-line messages."""
    name = errno.errorcode.get(err.errno or 0)
    text = err.strerror or str(err)
    return f"{text} ({name})" if name else text


def _umask() -> int:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    return 0o022


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


# --- the writer's lock ---------------------------------------------------------------------------


@contextlib.contextmanager
def waiting(wait: bool) -> Iterator[None]:
    """Within this block a writer whose run directory is locked waits for it (``--wait``)
    instead of exiting at once."""
    token = _wait.set(wait)
    try:
        yield
    finally:
        _wait.reset(token)


@dataclass
class _Held:
    fd: int
    pid: int
    depth: int = 1


_HELD: dict[str, _Held] = {}


def _holder_text(fd: int) -> str:
    try:
        info = json.loads(os.pread(fd, 4096, 0).decode() or "{}")
    except (OSError, ValueError, UnicodeDecodeError):
        info = {}
    if not isinstance(info, dict) or "pid" not in info:
        return "another soc (it is starting; no details yet)"
    return (f"pid {info.get('pid')} on host {info.get('host', '?')} ({info.get('command', '?')}), "
            f"since {info.get('since', '?')}")


def _command() -> str:
    first = Path(sys.argv[0]) if sys.argv and sys.argv[0] else Path("python")
    argv = [first.name, *sys.argv[1:]]
    if first.name == "__main__.py" and first.parent.name == "soc_cli":
        argv[0] = "soc"
    elif argv[0] in ("__main__.py", "-c", "-m") or argv[0].startswith("python"):
        argv[0] = "python"
    text = " ".join(argv)
    return text if len(text) <= 200 else text[:197] + "..."


def _acquire(run_dir: Path, note: Callable[[str], None] | None) -> int:
    path = run_dir / LOCK_NAME
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as err:
            raise ArtifactError(f"{run_dir}: cannot take the run directory's lock {path.name} "
                                f"({cause(err)}); soc writes here, so it must be a writable directory") from None
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _holder_text(fd)
                if not _wait.get():
                    raise ArtifactError(f"{run_dir}: in use by another soc: {holder}; wait for it to end, "
                                        f"or pass --wait") from None
                text = f"soc: waiting for {run_dir}: in use by {holder}"
                if note is not None:
                    note(text)
                else:
                    print(text, file=sys.stderr, flush=True)
                fcntl.flock(fd, fcntl.LOCK_EX)
            try:
                same = os.stat(path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if not same:    # the holder removed the file as it ended: lock the one there now
                os.close(fd)
                continue
            info = {"pid": os.getpid(), "host": socket.gethostname(), "command": _command(), "since": _now()}
            os.ftruncate(fd, 0)
            os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
            return fd
        except BaseException:
            with contextlib.suppress(OSError):
                os.close(fd)
            raise


@contextlib.contextmanager
def writer_lock(run_dir: str | Path, note: Callable[[str], None] | None = None) -> Iterator[None]:
    """Hold the run directory's exclusive writer lock (re-entrant within a process).

    Raises
    ------
    ArtifactError
        Another process holds it (and :func:`waiting` is off), or the lock file cannot be made.
    """
    run_dir = Path(run_dir)
    key = os.path.realpath(run_dir)
    held = _HELD.get(key)
    if held is not None and held.pid == os.getpid():
        held.depth += 1
        try:
            yield
        finally:
            held.depth -= 1
        return
    fd = _acquire(run_dir, note)
    _HELD[key] = _Held(fd, os.getpid())
    try:
        yield
    finally:
        del _HELD[key]
        path = run_dir / LOCK_NAME
        with contextlib.suppress(OSError):
            if os.stat(path).st_ino == os.fstat(fd).st_ino:
                os.unlink(path)
        os.close(fd)


def _holds_lock(run_dir: Path) -> bool:
    held = _HELD.get(os.path.realpath(run_dir))
    return held is not None and held.pid == os.getpid()


@contextlib.contextmanager
def _publish_lock(run_dir: Path, shared: bool) -> Iterator[None]:
    path = run_dir / PUBLISH_LOCK
    flags = (os.O_RDONLY if shared else os.O_RDWR | os.O_CREAT) | os.O_CLOEXEC
    try:
        fd = os.open(path, flags, 0o644)
    except OSError as err:
        if shared:       # no publication ever happened here (or the directory is not ours to lock)
            yield
            return
        raise ArtifactError(f"{run_dir}: cannot take the publication lock {path.name} ({cause(err)})") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH if shared else fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


@contextlib.contextmanager
def reading(run_dir: str | Path) -> Iterator[None]:
    """Read a run directory's published files as one consistent state (a shared lock on
    ``.soc.publish``).

    Raises
    ------
    ArtifactError
        A publication was interrupted here (its writer died between renames) and no writer has
        finished it since.
    """
    run_dir = Path(run_dir)
    with _publish_lock(run_dir, shared=True):
        for staging in _stagings(run_dir):
            journal = _journal(staging)
            if journal is not None:
                raise ArtifactError(
                    f"{run_dir}: the publication of {journal['set']}'s outputs was interrupted (its writer died "
                    f"between renames; {staging.name} holds the rest); any soc command that writes to it finishes "
                    f"it, e.g. `soc report {run_dir}`")
        yield


# --- temporaries and single files ------------------------------------------------------------------


def clean_temporaries(directory: str | Path) -> list[Path]:
    """Remove temporaries (``.<name>.tmp.*``) and unfinished staging directories in ``directory``.

    Call it only while holding the run directory's writer lock: every temporary is then a dead
    writer's (a live one's would be this process's, and it has none in flight here).
    """
    directory = Path(directory)
    removed: list[Path] = []
    if not directory.is_dir():
        return removed
    for entry in sorted(directory.iterdir()):
        if not entry.name.startswith(".") or TMP_MARK not in entry.name or entry.name.startswith(_STAGING):
            continue
        try:
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            else:
                entry.unlink()
            removed.append(entry)
        except OSError:
            pass
    return removed


def check_target(path: Path, root: Path) -> None:
    """Refuse a target whose parent components (below ``root``) are not directories, or which is
    itself a directory: before anything is written (one line naming the path)."""
    rel = path.relative_to(root)
    current = root
    for part in rel.parts[:-1]:
        current = current / part
        if current.exists() and not current.is_dir():
            raise ArtifactError(f"{current}: is a file, not a directory, so {path} cannot be written; "
                                f"move it away (nothing was replaced)")
    if path.is_dir() and not path.is_symlink():
        raise ArtifactError(f"{path}: is a directory, where soc writes a file; move it away (nothing was replaced)")


def _write_new(path: Path, data: bytes) -> None:
    """Write ``data`` to a new file (``O_EXCL``), fsynced."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o666 & ~_umask())
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
        os.fsync(fd)
    finally:
        os.close(fd)


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """Write one file atomically: an ``O_EXCL`` temporary beside it, fsynced, renamed over it,
    the directory fsynced.

    Raises
    ------
    ArtifactError
        The write failed (full disk, read-only directory, a path component that is a file): the
        old file is intact and the temporary removed.
    """
    path = Path(path)
    check_target(path, path.parent)
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}{TMP_MARK}", dir=path.parent)
    except OSError as err:
        raise ArtifactError(f"{path}: cannot be written ({cause(err)}); nothing was replaced") from None
    tmp = Path(tmp_name)
    try:
        try:
            os.fchmod(fd, 0o666 & ~_umask())
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view):]
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise ArtifactError(f"{path}: cannot be written ({cause(err)}); nothing was replaced") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


# --- the manifest and publications -------------------------------------------------------------------


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError, UnicodeDecodeError):
        return None


def _manifest(run_dir: Path) -> dict[str, Any]:
    data = _read_json(run_dir / MANIFEST)
    if not isinstance(data, dict) or not isinstance(data.get("sets"), dict):
        return {"format": _MANIFEST_FORMAT, "sets": {}}
    return data


def published(run_dir: str | Path) -> dict[str, str]:
    """Every member the manifest names (relative path -> sha256); empty without a manifest (a run
    directory made before manifests existed: nothing recorded, nothing to check)."""
    out: dict[str, str] = {}
    for entry in _manifest(Path(run_dir))["sets"].values():
        members = entry.get("members") if isinstance(entry, dict) else None
        if isinstance(members, dict):
            out.update({str(k): str(v) for k, v in members.items()})
    return out


def _stagings(run_dir: Path) -> list[Path]:
    try:
        return sorted(p for p in run_dir.iterdir() if p.name.startswith(_STAGING) and p.is_dir())
    except OSError:
        return []


def _journal(staging: Path) -> dict[str, Any] | None:
    data = _read_json(staging / _JOURNAL)
    if (isinstance(data, dict) and isinstance(data.get("set"), str) and isinstance(data.get("members"), dict)
            and isinstance(data.get("remove"), list)):
        return data
    return None


class Aside:
    """``fn()`` on a second thread from now (work that releases the GIL: an fsync, a read,
    hashlib's sha256 of a large buffer); :meth:`result` waits for it and returns its value or
    raises its error."""

    def __init__(self, fn: Callable[[], Any]) -> None:
        self._result: list[tuple[Any, BaseException | None]] = []

        def run() -> None:
            try:
                self._result.append((fn(), None))
            except BaseException as err:  # noqa: BLE001 - raised on the calling thread
                self._result.append((None, err))

        self._helper = threading.Thread(target=run, name="soc-aside", daemon=True)
        self._helper.start()

    def join(self) -> None:
        self._helper.join()

    def result(self) -> Any:
        self._helper.join()
        value, err = self._result[0]
        if err is not None:
            raise err
        return value


# The blocks a staged file is hashed in: large, so that a hash running beside a thread that
# holds the GIL (the report's drawing) waits for it twice a block at most (~5 ms each, the
# interpreter's switch interval) against ~45 ms of sha256 a block
_HASH_BLOCK = 64 * 2**20


def _file_sha256(fd: int, stop: threading.Event | None = None) -> str:
    """sha256 of an open file's bytes (``os.preadv`` into one reused buffer: no fresh pages per
    block); "" once ``stop`` is set (checked between blocks)."""
    h = hashlib.sha256()
    buf = bytearray(_HASH_BLOCK)
    view = memoryview(buf)
    offset = 0
    while True:
        if stop is not None and stop.is_set():
            return ""
        n = os.preadv(fd, [buf], offset)
        if n == 0:
            return h.hexdigest()
        h.update(view[:n])
        offset += n


def beside(here: Callable[[], Any], aside: Callable[[], Any]) -> tuple[Any, Any]:
    """``(here(), aside())``, ``aside`` on a second thread meanwhile (:class:`Aside`). Both are
    waited for; an error is raised once both have ended, ``here``'s first."""
    helper = Aside(aside)
    try:
        value = here()
    finally:
        helper.join()
    return value, helper.result()


def _safe_member(rel: str) -> str:
    parts = Path(rel).parts
    if not parts or Path(rel).is_absolute() or any(p in ("..", ".") for p in parts) or parts[0].startswith("."):
        raise ValueError(f"not a member name: {rel!r}")
    return str(Path(*parts))


def _roll_forward(run_dir: Path, staging: Path, journal: Mapping[str, Any]) -> list[str]:
    """Move the journal's members into place, drop what it removes, record the set in the
    manifest, remove the staging directory. Returns the members moved now."""
    moved = []
    for rel in journal["members"]:
        rel = _safe_member(rel)
        src, dst = staging / rel, run_dir / rel
        if src.is_file():
            dst.parent.mkdir(parents=True, exist_ok=True)
            os.replace(src, dst)
            _fsync_dir(dst.parent)
            moved.append(rel)
        kill_point(f"after-{rel}")
    for rel in journal["remove"]:
        with contextlib.suppress(FileNotFoundError):
            (run_dir / _safe_member(rel)).unlink()
    manifest = _manifest(run_dir)
    manifest["format"] = _MANIFEST_FORMAT
    manifest["sets"][journal["set"]] = {"members": dict(journal["members"]), "published": _now()}
    kill_point("before-manifest")
    write_bytes_atomic(run_dir / MANIFEST, (json.dumps(manifest, indent=1, sort_keys=True) + "\n").encode())
    kill_point("after-manifest")
    shutil.rmtree(staging, ignore_errors=True)
    return moved


def recover(run_dir: str | Path) -> list[str]:
    """Repair what dead writers left in ``run_dir`` (call it holding the writer lock): finish
    every publication whose journal was written, remove unfinished stagings and temporaries.

    Returns one note per publication finished.
    """
    run_dir = Path(run_dir)
    notes = []
    for staging in _stagings(run_dir):
        journal = _journal(staging)
        if journal is None:     # killed while staging: nothing of it was published
            shutil.rmtree(staging, ignore_errors=True)
            continue
        try:
            with _publish_lock(run_dir, shared=False):
                moved = _roll_forward(run_dir, staging, journal)
        except (OSError, ValueError) as err:
            detail = cause(err) if isinstance(err, OSError) else str(err)
            raise ArtifactError(f"{run_dir}: cannot finish the interrupted publication of {journal['set']}'s "
                                f"outputs in {staging.name} ({detail})") from None
        notes.append(f"soc: finished publishing {journal['set']}'s outputs, which a writer killed between its "
                     f"renames had left half-published ({len(moved)} of {len(journal['members'])} files moved now: "
                     f"{', '.join(moved) or 'none'})")
    clean_temporaries(run_dir)
    figures = run_dir / "figures"
    if figures.is_dir() and not figures.is_symlink():
        clean_temporaries(figures)
    return notes


@dataclass
class Publication:
    """The outputs of one command, staged privately in the run directory, published together.

    Parameters
    ----------
    run_dir : the run directory (its writer lock held)
    name : the set (a stage's name); its members in the manifest are replaced by this one's
    keep : members of the set's previous version that stay (``soc report`` keeps evaluation.h5)
    candidates : files that may belong to an older version of the set (made before manifests):
        removed when this version does not have them
    """

    run_dir: Path
    name: str
    keep: tuple[str, ...] = ()
    candidates: tuple[str, ...] = ()
    members: dict[str, str] = field(default_factory=dict)
    staging: Path | None = None
    journaled: bool = False
    # add_file's files whose fsync and sha256 are still running (settle waits for them)
    _unsettled: dict[str, tuple[Any, "Aside", "Aside", threading.Event]] = field(default_factory=dict, repr=False)

    def _dir(self) -> Path:
        if self.staging is None:
            try:
                self.staging = Path(tempfile.mkdtemp(prefix=_STAGING, dir=self.run_dir))
            except OSError as err:
                raise ArtifactError(f"{self.run_dir}: cannot stage {self.name}'s outputs ({cause(err)}); "
                                    "nothing was replaced") from None
        return self.staging

    def add(self, rel: str, data: bytes) -> Path:
        """Stage member ``rel`` (a path relative to the run directory) with ``data``; its path in
        the staging directory."""
        rel = _safe_member(rel)
        check_target(self.run_dir / rel, self.run_dir)
        target = self._dir() / rel
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            _write_new(target, data)
        except OSError as err:
            self.discard()
            raise ArtifactError(f"{self.run_dir / rel}: cannot be written ({cause(err)}); nothing was "
                                "replaced") from None
        self.members[rel] = hashlib.sha256(data).hexdigest()
        return target

    def add_file(self, rel: str, write: Callable[[Path], Any], settle_later: bool = False) -> Path:
        """Stage member ``rel`` as the file ``write(path)`` makes at the staging path (an artifact
        too large to build in memory); fsynced and hashed from the file. Its path.

        The fsync (the disk's write-back) and the sha256 (from the page cache) run on two helper
        threads: at 10^6 states evaluation.h5 is 4.9 GB, ~4 s of hashing. ``settle_later``: the
        call returns while they run (the caller draws the report from the file meanwhile) and
        :meth:`settle` waits for them, as :meth:`publish` does; until then ``members`` has no
        entry for ``rel``. Otherwise this call waits for them itself.
        """
        rel = _safe_member(rel)
        check_target(self.run_dir / rel, self.run_dir)
        target = self._dir() / rel
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            write(target)
            fh = open(target, "rb")
        except OSError as err:
            self.discard()
            raise ArtifactError(f"{self.run_dir / rel}: cannot be written ({cause(err)}); nothing was "
                                "replaced") from None
        stop = threading.Event()
        self._unsettled[rel] = (fh, Aside(lambda: _file_sha256(fh.fileno(), stop)),
                                Aside(lambda: os.fsync(fh.fileno())), stop)
        if not settle_later:
            self.settle()
        return target

    def settle(self) -> None:
        """Wait for the fsync and sha256 of the files :meth:`add_file` staged: their hashes into
        ``members``. A failed write-back or read is the one-line ArtifactError, the staging
        dropped."""
        failed = None
        for rel, (fh, hashing, syncing, _) in list(self._unsettled.items()):
            del self._unsettled[rel]
            try:
                hashing.join()
                syncing.join()
                self.members[rel] = hashing.result()
                syncing.result()
            except OSError as err:
                failed = failed or (rel, err)
            finally:
                fh.close()
        if failed is not None:
            self.discard()
            raise ArtifactError(f"{self.run_dir / failed[0]}: cannot be written ({cause(failed[1])}); nothing "
                                "was replaced") from None

    def _drop_unsettled(self) -> None:
        """Stop the hashes still running (at their next block), wait for them and the fsyncs, and
        close their files: no helper thread outlives a discarded publication."""
        for fh, hashing, syncing, stop in self._unsettled.values():
            stop.set()
            hashing.join()
            syncing.join()
            fh.close()
        self._unsettled.clear()

    def discard(self) -> None:
        """Drop what was staged (nothing published); once the journal is written the staging
        stays for the next writer to finish."""
        self._drop_unsettled()
        if self.staging is not None and not self.journaled:
            shutil.rmtree(self.staging, ignore_errors=True)
            self.staging = None

    def publish(self) -> list[str]:
        """Publish the staged members as the set (all or none); the members of the set's
        previous version that it no longer has are removed. Returns those removed."""
        self.settle()
        staging = self._dir()
        journaled = False
        try:
            for rel in self.members:
                check_target(self.run_dir / rel, self.run_dir)
            kill_point("staged")
            with _publish_lock(self.run_dir, shared=False):
                old = _manifest(self.run_dir)["sets"].get(self.name, {})
                old_members = old.get("members", {}) if isinstance(old, dict) else {}
                members = {**{k: v for k, v in old_members.items() if k in self.keep}, **self.members}
                gone = [rel for rel in dict.fromkeys([*old_members, *self.candidates])
                        if rel not in members and rel not in self.keep and (self.run_dir / rel).is_file()]
                journal = {"set": self.name, "members": members, "remove": gone, "started": _now()}
                _write_new(staging / _JOURNAL, json.dumps(journal).encode())
                _fsync_dir(staging)
                journaled = self.journaled = True
                kill_point("after-journal")
                _roll_forward(self.run_dir, staging, journal)
        except BaseException as err:
            if not journaled:
                self.discard()
            elif isinstance(err, (OSError, ArtifactError)):
                detail = cause(err) if isinstance(err, OSError) else str(err)
                raise ArtifactError(
                    f"{self.run_dir}: publishing {self.name}'s outputs stopped part-way ({detail}); {staging.name} "
                    "holds the rest and the next soc command that writes here finishes it") from None
            if isinstance(err, OSError):
                raise ArtifactError(f"{self.run_dir}: publishing {self.name}'s outputs failed ({cause(err)}); "
                                    "nothing was replaced") from None
            raise
        self.staging = None
        return gone
