"""Nothing soc starts outlives it: signals, children that die with it, private scratch directories.

Standard library only (it is imported by the process pool's forkserver before anything else).

Signals. SIGTERM and SIGHUP are handled like Ctrl-C (:func:`signals_as_interrupts`): the signal
raises :class:`Terminated`, a :class:`KeyboardInterrupt`, in the main thread, so every cleanup
an interrupt runs (executors closed with ``abort``, children reaped, temporaries removed) runs
for them too; the command line exits ``128 + signal`` (130, 143, 129).

Children, also when soc is killed with SIGKILL (no cleanup of its own runs then):

- the process pool's forkserver gets ``PR_SET_PDEATHSIG`` (Linux: the kernel sends it SIGKILL
  when the thread of soc that started it ends; soc starts it from its main thread,
  :func:`start_forkserver`), and each pool worker too, on the forkserver (:func:`die_with_parent`):
  the chain is the kernel's, it needs no Python thread of the worker to run (a model may hold the
  GIL for a long step). Each worker also watches a pipe whose write end only soc holds
  (:func:`parent_watch`, :func:`exit_when_closed`) where there is no prctl or the forkserver was
  started from another thread. The multiprocessing resource tracker exits on its own once all of
  them are gone (it reads end-of-file on its pipe).
- a command model's child runs in a session of its own (a terminal's Ctrl-C reaches soc, which
  stops it); its whole process group is registered with :class:`Reaper`, a small watchdog
  process (one per soc process that has such children) that kills the registered groups with
  SIGKILL when it reads end-of-file from soc, that is when soc ends in any way.

Scratch directories (:class:`PrivateDir`): made with mode 0700 and held under an ``flock`` by
the live owner, removed at close; a directory of the same prefix left by a soc that was killed
is removed by the next one, which can prove its owner dead (the lock is free) — never one whose
owner still runs.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import errno
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
from typing import Iterator

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX
    fcntl = None

__all__ = ["Terminated", "signals_as_interrupts", "ignoring_hangup", "exit_code", "MARKER", "mark_tree",
           "set_pdeathsig", "die_with_parent", "start_forkserver", "multiprocessing_tempdir", "parent_watch",
           "exit_when_closed", "Reaper", "reaper", "PrivateDir", "sweep_stale"]

# Set by soc's command line to its own pid (unless a soc above it set it): every process soc
# starts inherits it, so the processes of one soc's tree can be found (the tests read /proc).
MARKER = "SOC_PARENT_PID"
_FORKSERVER_PARENT = "_SOC_FORKSERVER_PARENT"   # soc's pid, for the forkserver's start only
_PR_SET_PDEATHSIG = 1

# -- signals -------------------------------------------------------------------------------------

HANDLED = (signal.SIGTERM, signal.SIGHUP) if hasattr(signal, "SIGHUP") else (signal.SIGTERM,)


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised in the main thread: an interrupt (the same cleanup as Ctrl-C)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def exit_code(interrupt: KeyboardInterrupt) -> int:
    """``128 + signal``: 130 for Ctrl-C, 143 for SIGTERM, 129 for SIGHUP."""
    return 128 + getattr(interrupt, "signum", signal.SIGINT)


@contextlib.contextmanager
def signals_as_interrupts() -> Iterator[None]:
    """SIGTERM and SIGHUP raise :class:`Terminated` in the main thread while inside (the handlers
    before are restored after). The first one raises; later ones are ignored, so that a second
    SIGTERM cannot cut the cleanup the first started. Elsewhere than in the main thread: nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    fired = []

    def handler(signum, frame):
        if not fired:
            fired.append(signum)
            raise Terminated(signum)

    previous = {s: signal.signal(s, handler) for s in HANDLED}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def mark_tree() -> None:
    """Name this process in :data:`MARKER` for everything it starts (unless a soc above it did)."""
    os.environ.setdefault(MARKER, str(os.getpid()))


# -- children that die with soc ------------------------------------------------------------------

_libc = None


def set_pdeathsig(sig: int = signal.SIGKILL) -> bool:
    """Ask the kernel to send ``sig`` to this process when the thread that made it ends
    (``prctl(PR_SET_PDEATHSIG)``, Linux). False where it cannot (another system, no libc)."""
    global _libc
    if not sys.platform.startswith("linux"):
        return False
    try:
        if _libc is None:
            _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        return _libc.prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def die_with_parent(parent: int | None = None) -> None:
    """SIGKILL this process when its parent ends; if ``parent`` (a pid) has already ended (this
    process was reparented before the request took effect), end now."""
    if set_pdeathsig() and parent is not None and os.getppid() != parent:
        os._exit(1)


def start_forkserver() -> None:
    """Start multiprocessing's forkserver (if it is not running) from this thread; from the main
    thread, the forkserver dies with this process (its preload imports this module, which reads
    :data:`_FORKSERVER_PARENT`). From another thread it is started without (a thread that ends
    would kill it); the workers' pipe watch still ends the pool with soc."""
    from multiprocessing import forkserver

    multiprocessing_tempdir()
    main = threading.current_thread() is threading.main_thread()
    if main:
        os.environ[_FORKSERVER_PARENT] = str(os.getpid())
    with ignoring_hangup():   # a terminal's hangup reaches soc's group: soc ends the pool
        try:
            forkserver.ensure_running()       # and, before it, the resource tracker
        finally:
            if main:
                os.environ.pop(_FORKSERVER_PARENT, None)


@contextlib.contextmanager
def ignoring_hangup() -> Iterator[None]:
    """From the main thread: SIGHUP ignored inside, so that the processes started there inherit
    the ignoring (a terminal's hangup goes to soc's whole process group; soc ends its children
    itself). A hangup to soc inside is lost. Elsewhere: nothing."""
    if not hasattr(signal, "SIGHUP") or threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGHUP, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGHUP, previous)


_mp_dir: "PrivateDir | None" = None


def multiprocessing_tempdir() -> str:
    """multiprocessing's temporary directory of this process (the forkserver's socket): a
    :class:`PrivateDir` ``soc-mp-*`` instead of its own ``pymp-*``, which a killed process would
    leave behind; removed at exit as multiprocessing removes its own. One already made is kept."""
    global _mp_dir
    from multiprocessing import current_process, util

    config = current_process()._config          # where multiprocessing.util.get_temp_dir looks
    if config.get("tempdir") is None:
        _mp_dir = PrivateDir("soc-mp-")
        config["tempdir"] = _mp_dir.path
        util.Finalize(None, _mp_dir.remove, exitpriority=-100)
    return config["tempdir"]


def _in_forkserver() -> None:
    """At import: in the forkserver soc started from its main thread, die with soc."""
    parent = os.environ.pop(_FORKSERVER_PARENT, None)
    if parent is not None and parent.isdigit() and os.getppid() == int(parent):
        die_with_parent(int(parent))


_in_forkserver()

_watch: tuple[int, object, object] | None = None     # (owner pid, read end, write end)


def parent_watch():
    """The read end of a pipe whose write end only this process holds (made once per process):
    a worker given it (a :class:`multiprocessing.connection.Connection`, passed at its start)
    reads end-of-file when this process ends, however it ends."""
    global _watch
    if _watch is None or _watch[0] != os.getpid():
        import multiprocessing

        reader, writer = multiprocessing.Pipe(duplex=False)
        _watch = (os.getpid(), reader, writer)
    return _watch[1]


def exit_when_closed(reader) -> threading.Thread:
    """In a worker: a daemon thread that ends the process (``os._exit``) when ``reader``
    (:func:`parent_watch` of the parent) reads end-of-file."""

    def watch() -> None:
        try:
            while True:
                reader.recv_bytes()       # nothing is ever sent
        except (EOFError, OSError):
            pass
        os._exit(1)

    thread = threading.Thread(target=watch, name="soc-parent-watch", daemon=True)
    thread.start()
    return thread


# The watchdog: reads "+pgid" / "-pgid" lines on stdin; at end-of-file (soc ended) kills the
# groups still registered. Its own session: a terminal's signals do not reach it.
_REAPER_CODE = r"""
import os, signal
groups, rest = set(), b""
while True:
    try:
        chunk = os.read(0, 4096)
    except InterruptedError:
        continue
    if not chunk:
        break
    *lines, rest = (rest + chunk).split(b"\n")
    for line in lines:
        if line[:1] == b"+":
            groups.add(int(line[1:]))
        elif line[:1] == b"-":
            groups.discard(int(line[1:]))
for group in groups:
    try:
        os.killpg(group, signal.SIGKILL)
    except OSError:
        pass
"""


class Reaper:
    """A watchdog process that kills the registered process groups when this process ends.

    :meth:`watch` a group once its leader is started, :meth:`forget` it once it is reaped. One
    per process (:func:`reaper`); a process that inherited it through ``fork`` makes its own.
    """

    def __init__(self) -> None:
        self.owner = os.getpid()
        self._lock = threading.Lock()
        self._proc = subprocess.Popen([sys.executable, "-I", "-S", "-c", _REAPER_CODE], stdin=subprocess.PIPE,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, close_fds=True,
                                      start_new_session=True, bufsize=0)
        self.pid = self._proc.pid

    def _send(self, line: str) -> bool:
        with self._lock:
            try:
                os.write(self._proc.stdin.fileno(), line.encode())
                return True
            except (OSError, ValueError):
                return False

    def watch(self, group: int) -> bool:
        """Kill process group ``group`` if this process ends before :meth:`forget`; False if the
        watchdog is gone (then nothing watches the group)."""
        return self._send(f"+{int(group)}\n")

    def forget(self, group: int) -> None:
        self._send(f"-{int(group)}\n")

    def alive(self) -> bool:
        return self._proc.poll() is None


_reaper: Reaper | None = None
_reaper_lock = threading.Lock()


def reaper() -> Reaper | None:
    """This process's :class:`Reaper` (started on first need), or None if it cannot start."""
    global _reaper
    with _reaper_lock:
        if _reaper is None or _reaper.owner != os.getpid() or not _reaper.alive():
            if _reaper is not None and _reaper.owner != os.getpid():
                _reaper._proc.returncode = 0     # the parent's: keep Popen from waiting on it
            try:
                _reaper = Reaper()
            except OSError:
                _reaper = None
        return _reaper


# -- private scratch directories -----------------------------------------------------------------


class PrivateDir:
    """A directory only this user can enter (mode 0700), under ``parent`` (the system's temporary
    directory by default), named ``prefix`` + a random part, held under an exclusive ``flock``
    for as long as it is open; :meth:`remove` deletes it. Making one first removes the stale
    directories of the same prefix and owner whose lock is free (their owner ended without
    removing them, e.g. killed)."""

    def __init__(self, prefix: str, parent: str | None = None) -> None:
        parent = parent or tempfile.gettempdir()
        sweep_stale(prefix, parent)
        for _ in range(10):
            path = tempfile.mkdtemp(prefix=prefix, dir=parent)
            fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
            if fcntl is not None:
                fcntl.flock(fd, fcntl.LOCK_EX)        # a sweeper holding it briefly is removing it
            try:
                same = os.path.samestat(os.fstat(fd), os.stat(path))
            except OSError:
                same = False
            if same:
                self.path, self._fd = path, fd
                return
            os.close(fd)                              # swept before it was locked: another name
        raise OSError(errno.EEXIST, f"cannot make a private directory {prefix}* in {parent}")

    def remove(self) -> None:
        """Delete the directory and its contents, then release the lock (idempotent)."""
        fd, self._fd = self._fd, None
        if fd is None:
            return
        shutil.rmtree(self.path, ignore_errors=True)
        os.close(fd)

    def __enter__(self) -> "PrivateDir":
        return self

    def __exit__(self, *exc) -> None:
        self.remove()


def sweep_stale(prefix: str, parent: str | None = None) -> list[str]:
    """Remove the directories ``parent/prefix*`` of this user whose ``flock`` is free (their
    owner has ended); those whose owner still runs are left alone. The paths removed."""
    if fcntl is None:
        return []
    parent = parent or tempfile.gettempdir()
    removed = []
    try:
        names = [n for n in os.listdir(parent) if n.startswith(prefix)]
    except OSError:
        return []
    for name in names:
        path = os.path.join(parent, name)
        try:
            fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0) | getattr(os, "O_NOFOLLOW", 0))
        except OSError:
            continue
        try:
            st = os.fstat(fd)
            if st.st_uid != os.getuid() or not os.path.samestat(st, os.lstat(path)):
                continue
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                continue                              # its owner runs
            shutil.rmtree(path, ignore_errors=True)
            removed.append(path)
        except OSError:
            continue
        finally:
            os.close(fd)
    return removed

