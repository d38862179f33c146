"""Simulators in any language: a child process that speaks the soc protocol on stdin/stdout.

``model: {command: [program, arg, ...], params: {...}, timeout_s: 60}`` starts ``program`` as a
child process and talks to it in binary frames (docs/models.md "The protocol (version 1)" is the spec a
simulator's author reads; this docstring is the implementer's summary, version 2 included).

Versions
--------
HELLO's ``b`` is 1, the version every child speaks, so a version-1 child (which may refuse any
other number) works unchanged. A child that speaks version 2 says so in READY: ``"protocol": 2``
(optional) and ``"n_w": N`` (its disturbance channels; declaring ``n_w`` *is* choosing version
2). Then every STEP carries W (B, n_w) as well, between U and X (``U, W, X``: the rows of X
still come last, so that a child can step each as it arrives); the disturbance of a noise-free
call (``w`` None) is sent as zeros. Nothing else changes.

Frames
------
Every message, both ways, is a 16-byte header and a payload::

    bytes 0-3    magic  b"SOCP"
    bytes 4-7    uint32 type
    bytes 8-11   uint32 a
    bytes 12-15  uint32 b

all little-endian; arrays are little-endian float64, row-major, one row per rollout. STEP sends
U before X so that a simulator can step each row of X as it arrives and write its row of X'
at once (soc reads the reply while it writes the request).

====  =======  ===========  ===================  ========================  =============================
type  name     direction    a                    b                         payload
====  =======  ===========  ===================  ========================  =============================
1     HELLO    soc -> sim   JSON length          protocol version (1)      ``model.params`` as JSON
2     READY    sim -> soc   JSON length          float64 count after it    JSON metadata, x0, coords
3     STEP     soc -> sim   B                    k                         U (B, n_u), [W (B, n_w)], X (B, n_x)
4     STATE    sim -> soc   B                    0                         X' (B, n_x)
5     OBSERVE  soc -> sim   B                    0                         X (B, n_x)
6     OUTPUT   sim -> soc   B                    0                         Y (B, n_y)
7     BYE      soc -> sim   0                    0                         none: the child exits, code 0
9     ERROR    sim -> soc   message length       0                         UTF-8 text, instead of a reply
====  =======  ===========  ===================  ========================  =============================

READY's JSON holds ``n_x, n_u, n_y, dt`` and optionally :data:`OPTIONAL_KEYS` (``n_w`` and
``protocol``: version 2, above); after it come
``b = n_x (1 + coords_dim)`` float64: the initial state, then the coordinates (``coords_dim``
per state, none by default).

The child's life
----------------
Started at construction (the handshake gives the dimensions), in the config file's directory
(``base_dir``; a relative program path is resolved there, a bare name on ``PATH``), in a
session of its own, so a Ctrl-C in the terminal reaches soc, which then stops the child,
rather than both at once. Every exchange polls the child's stdout and stderr while it writes
the request (a child may answer row by row), so neither side can block the other; a reply that
does not arrive within ``timeout_s`` seconds, a child that exits or writes something that is
not a frame, or an ERROR reply, is a :class:`~soc_cli.errors.ModelError` of one line that names
the call (step's ``k``; observe's is added by :class:`~soc_cli.models.CheckedModel`, which knows
it), the exit status and the last line the child wrote on stderr, and the child is
killed (its whole process group) and reaped before the error is raised. On an interrupt in the
middle of an exchange the child is killed too (the stream is in an unknown state). Otherwise
it is stopped by BYE (then killed if it has not exited within a second) when the model is
closed, garbage-collected or the interpreter exits; what it left in its process group is
killed with it. If soc ends without stopping it (SIGKILL, a crash), its group is killed by
soc's watchdog process (:class:`soc_cli.lifetime.Reaper`), which reads end-of-file from soc
then. No threads.

Processes: a model rebuilt from its spec (``build_model(m.spec, base_dir=m.base_dir)``) or
unpickled (:meth:`SubprocessModel.__reduce__` rebuilds it) starts a child of its own; a model
inherited through ``fork`` starts its own child at its first call and never touches its
parent's. A model that lost its child (an error, :meth:`close`) starts a new one at the next
call.
"""

from __future__ import annotations

import enum
import json
import math
import os
import select
import shutil
import signal
import struct
import subprocess
import threading
import time
import weakref
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

try:
    import fcntl  # POSIX: the pipes' buffer size
except ImportError:  # pragma: no cover - Windows, where this model does not run (no poll on pipes)
    fcntl = None

from .. import lifetime
from ..errors import ModelError
from .checked import check_step_args

__all__ = ["SubprocessModel", "Msg", "MAGIC", "PROTOCOL_VERSION", "PROTOCOL_VERSIONS", "HEADER", "DEFAULT_TIMEOUT_S",
           "REQUIRED_KEYS", "OPTIONAL_KEYS", "resolve_command"]

MAGIC = b"SOCP"
PROTOCOL_VERSION = 1          # what HELLO offers: the version every child speaks
PROTOCOL_VERSIONS = (1, 2)    # what a child may declare in READY ("protocol"; n_w means 2)
HEADER = struct.Struct("<4sIII")
DEFAULT_TIMEOUT_S = 60.0

_KEY = "model.command"
_GRACE_S = 1.0            # how long a child may take to exit after BYE before it is killed
_STDERR_TAIL = 8192       # bytes of the child's stderr kept for messages
_MAX_TEXT = 256 << 20     # largest JSON or error text a child may send
_U32 = 1 << 32
_PIPE_BYTES = 1 << 20  # pipe buffer asked for (Linux caps it at /proc/sys/fs/pipe-max-size)


class Msg(enum.IntEnum):
    HELLO = 1
    READY = 2
    STEP = 3
    STATE = 4
    OBSERVE = 5
    OUTPUT = 6
    BYE = 7
    ERROR = 9


REQUIRED_KEYS = ("n_x", "n_u", "n_y", "dt")
# The optional metadata of the plugin interface (docs/models.md "Optional attributes"), checked by CheckedModel, and
# coords_dim: how many float64 per state follow the initial state (0: no coords; 1: (n_x,)).
OPTIONAL_KEYS = ("coords_dim", "grid_shape", "coords_unit", "state_name", "state_unit", "input_name",
                 "u_lower", "u_upper", "input_names", "output_names", "default_cost", "stochastic",
                 "n_w", "protocol")


def resolve_command(command: Sequence[str], base_dir: str | None) -> list[str]:
    """The argv to run: the program resolved, its arguments as given.

    A program with a path separator is a file, relative to ``base_dir`` (the config's
    directory; the working directory without one); a bare name is looked up on ``PATH``.
    """
    program = command[0]
    if os.sep in program or (os.altsep and os.altsep in program):
        path = Path(program).expanduser()
        if not path.is_absolute():
            path = Path(os.path.normpath(Path(base_dir or os.getcwd()) / path))
        where = "beside the config" if base_dir else "in the working directory"
        if not path.is_file():
            hint = ""
            if (path.parent / "Makefile").is_file():
                hint = f"; {path.parent} has a Makefile: build it with `make -C {path.parent}` (the examples: `make examples`)"
            raise ModelError(f"{_KEY}: program {program!r} not found (looked for {path}, {where}){hint}")
        if not os.access(path, os.X_OK):
            raise ModelError(f"{_KEY}: {path} is not executable (chmod +x it, or name its interpreter first, "
                             f"e.g. command: [python3, {program}])")
        return [str(path), *command[1:]]
    found = shutil.which(program)
    if found is None:
        raise ModelError(f"{_KEY}: program {program!r} not found on PATH "
                         f"(a program beside the config is named by its path: ./{program})")
    return [found, *command[1:]]


def _describe_exit(code: int) -> str:
    if code < 0:
        try:
            name = f" ({signal.Signals(-code).name})"
        except ValueError:
            name = ""
        return f"was killed by signal {-code}{name}"
    return f"exited with code {code}"


def _reap(proc: subprocess.Popen, owner: int, graceful: bool, reaper: lifetime.Reaper | None = None) -> None:
    """Stop and reap a child, and what it left in its process group (a finalizer: it must not
    refer to the model)."""
    if os.getpid() != owner:  # a copy inherited through fork: the child is not ours to stop
        return
    if proc.returncode is None and proc.poll() is None:
        if graceful:
            try:
                os.write(proc.stdin.fileno(), HEADER.pack(MAGIC, Msg.BYE, 0, 0))
            except (OSError, ValueError):
                pass
            _close(proc.stdin)
            try:
                proc.wait(_GRACE_S)
            except subprocess.TimeoutExpired:
                pass
        if proc.returncode is None:
            try:
                os.killpg(proc.pid, signal.SIGKILL)  # its own session: the group is the child's
            except (ProcessLookupError, PermissionError):
                proc.kill()
            proc.wait()
    try:  # the group outlives its leader while it has members (a wrapper script's own children)
        os.killpg(proc.pid, signal.SIGKILL)
    except OSError:
        pass
    if reaper is not None:
        reaper.forget(proc.pid)
    for stream in (proc.stdin, proc.stdout, proc.stderr):
        _close(stream)


def _close(stream: Any) -> None:
    try:
        stream.close()
    except (OSError, ValueError):
        pass


class _Failure(Exception):
    """Raised inside an exchange; turned into a ModelError once the child is reaped."""

    def __init__(self, message: str, stderr: str = "call") -> None:
        super().__init__(message)
        # quote the child's last stderr line: "always" (a death: its last words, whenever written;
        # say when there is none), "call" (only a line written during the failed exchange: a
        # healthy child's progress line from an earlier call is not this failure's), "never"
        self.stderr = stderr


class _Child:
    """One running child process and the plumbing of its exchanges."""

    def __init__(self, argv: list[str], cwd: str, timeout_s: float) -> None:
        self.timeout_s = timeout_s
        try:
            self.proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                         stderr=subprocess.PIPE, cwd=cwd, bufsize=0, start_new_session=True)
        except OSError as err:
            raise ModelError(f"{_KEY}: cannot start {argv[0]!r}: {err.strerror or err}") from None
        self.owner = os.getpid()
        self.pid = self.proc.pid
        # its group is killed when soc ends without stopping it (SIGKILL, a crash): the watchdog
        self._reaper = lifetime.reaper()
        if self._reaper is not None:
            self._reaper.watch(self.pid)
        self._in, self._out, self._err = (s.fileno() for s in (self.proc.stdin, self.proc.stdout, self.proc.stderr))
        for fd in (self._in, self._out, self._err):
            os.set_blocking(fd, False)
        for fd in (self._in, self._out):  # fewer context switches per large batch (Linux; best effort)
            try:
                fcntl.fcntl(fd, fcntl.F_SETPIPE_SZ, _PIPE_BYTES)
            except (AttributeError, OSError):
                pass
        self._poll = select.poll()
        self._poll.register(self._out, select.POLLIN)
        self._poll.register(self._err, select.POLLIN)
        self._err_open = True
        self._tail = bytearray()
        self._err_bytes = 0      # stderr bytes read so far, and at the start of the current exchange
        self._err_mark = 0
        self._finalizer = weakref.finalize(self, _reap, self.proc, self.owner, True, self._reaper)

    # -- lifetime --------------------------------------------------------------------------

    def alive(self) -> bool:
        return self._finalizer.alive and os.getpid() == self.owner

    def stop(self, graceful: bool = True) -> None:
        """BYE (graceful) or kill; always reaped."""
        if self._finalizer.alive:
            self._finalizer.detach()
            _reap(self.proc, self.owner, graceful, self._reaper)

    def abandon(self) -> None:
        """In a process that inherited this child through fork: let go without stopping it."""
        if self._finalizer.alive:
            self._finalizer.detach()
            for stream in (self.proc.stdin, self.proc.stdout, self.proc.stderr):
                _close(stream)
            self.proc.returncode = 0  # not our child: keep Popen from waiting on it

    # -- one exchange ----------------------------------------------------------------------

    def exchange(self, frames: list[Any], expect: Msg, rows: int, body: np.ndarray | None,
                 what: str) -> tuple[tuple[int, int], Any]:
        """Send ``frames``; read the reply, of type ``expect`` with ``a == rows``.

        ``body``: the array the reply's payload is read into (a fresh C-contiguous array, so
        that what the model returns is laid out as any numpy result), of the size the reply
        must have; None for READY, whose size its header gives. Returns the header's ``(a, b)`` and the payload. Raises
        ModelError (the child killed and reaped first); any other exception (an interrupt)
        kills the child too.
        """
        self._drain_stderr()      # what the child wrote before this call is not this call's
        self._err_mark = self._err_bytes
        try:
            return self._exchange(frames, expect, rows, body, what)
        except _Failure as failure:
            words = self._last_words(failure.stderr, str(failure))  # before the pipes close
            self.stop(graceful=False)
            raise ModelError(f"{_KEY}: {failure}{words}") from None
        except BaseException:
            self.stop(graceful=False)
            raise

    def _exchange(self, frames, expect, rows, body, what):
        deadline = time.monotonic() + self.timeout_s
        pending = [m for m in (memoryview(f).cast("B") for f in frames) if m.nbytes]
        header = bytearray(HEADER.size)
        payload = memoryview(body).cast("B") if body is not None else memoryview(bytearray())
        got_h = got_p = 0
        need_p = None  # the payload's length, once the header is read
        writing = False
        while True:
            if pending:
                pending = self._write(pending, what)
                if pending and not writing:
                    self._poll.register(self._in, select.POLLOUT)
                    writing = True
                elif not pending and writing:
                    self._poll.unregister(self._in)
                    writing = False
            if need_p is None:  # the header, and as much of the payload as is there
                n = self._read([memoryview(header)[got_h:], payload])
                if n > 0:
                    got_h, got_p = min(HEADER.size, got_h + n), max(0, got_h + n - HEADER.size)
            elif got_p < need_p:
                n = self._read([payload[got_p:need_p]])
                got_p += max(n, 0)
            else:
                n = None
            if n == 0:
                self._died(what)
            if need_p is None and got_h == HEADER.size:
                need_p = self._check_header(header, expect, rows, payload.nbytes if body is not None else None, what)
                if need_p > payload.nbytes:  # READY, or an ERROR text longer than the reply
                    bigger = memoryview(bytearray(need_p))
                    bigger[:got_p] = payload[:got_p]
                    payload = bigger
            if need_p is not None and got_p >= need_p:
                _, kind, a, b = HEADER.unpack(header)
                if kind == Msg.ERROR:
                    text = bytes(payload[:need_p]).decode("utf-8", "replace").strip().splitlines()
                    raise _Failure(f"the simulator reported an error during {what}: "
                                   f"{' / '.join(t.strip() for t in text) or '(an empty message)'}")
                if pending:
                    raise _Failure(f"the simulator answered {what} before reading all of the request")
                return (a, b), (body if body is not None else payload.obj)
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise _Failure(f"the simulator did not answer {what} within model.timeout_s = "
                               f"{self.timeout_s:g} s (it was killed)")
            for fd, event in self._poll.poll(max(1, math.ceil(remaining * 1000))):
                if fd == self._err:
                    self._drain_stderr()

    def _write(self, pending: list[memoryview], what: str) -> list[memoryview]:
        try:
            n = os.writev(self._in, pending[:512])
        except BlockingIOError:
            return pending
        except (BrokenPipeError, ConnectionResetError):
            self._died(what, stopped_reading=True)
        while n and pending:
            first = pending[0]
            if n >= first.nbytes:
                n -= first.nbytes
                pending.pop(0)
            else:
                pending[0] = first[n:]
                n = 0
        return pending

    def _read(self, into: list[memoryview]) -> int:
        """Bytes read into the buffers ``into``: > 0, 0 at end of file, -1 when nothing is there yet."""
        try:
            return os.readv(self._out, [m for m in into if m.nbytes] or into[:1])
        except BlockingIOError:
            return -1

    def _check_header(self, header: bytearray, expect: Msg, rows: int, reply_bytes: int | None, what: str) -> int:
        """The payload length the header announces, after checking it is the reply expected."""
        magic, kind, a, b = HEADER.unpack(header)
        if magic != MAGIC:
            start = bytes(header)
            raise _Failure(f"the simulator's answer to {what} is not a protocol frame (it starts with {start!r}; "
                           "does it print to stdout? diagnostics belong on stderr)")
        if kind == Msg.ERROR:
            if a > _MAX_TEXT:
                raise _Failure(f"the simulator's ERROR frame during {what} announces {a} bytes of text")
            return a
        if kind != expect:
            name = Msg(kind).name if kind in Msg._value2member_map_ else f"unknown type {kind}"
            raise _Failure(f"the simulator answered {what} with a {name} frame, expected {expect.name}")
        if reply_bytes is None:  # READY: a bytes of JSON, then b float64
            if a > _MAX_TEXT:
                raise _Failure(f"the simulator's READY frame announces {a} bytes of JSON")
            return a + 8 * b
        if a != rows:
            raise _Failure(f"the simulator answered {what} with {a} rows, expected {rows}")
        return reply_bytes

    def _drain_stderr(self) -> None:
        while self._err_open:
            try:
                chunk = os.read(self._err, 65536)
            except BlockingIOError:
                return
            except OSError:
                chunk = b""
            if not chunk:
                self._poll.unregister(self._err)
                self._err_open = False
                return
            self._tail += chunk
            self._err_bytes += len(chunk)
            del self._tail[:-_STDERR_TAIL]

    def _died(self, what: str, stopped_reading: bool = False) -> None:
        """The child closed its end: wait briefly for its exit status, then fail."""
        try:
            code = self.proc.wait(min(_GRACE_S, self.timeout_s))
        except subprocess.TimeoutExpired:
            part = "stopped reading its input" if stopped_reading else "closed its stdout"
            raise _Failure(f"the simulator {part} during {what} (it was killed)", stderr="always") from None
        raise _Failure(f"the simulator {_describe_exit(code)} during {what}", stderr="always")

    def _last_words(self, scope: str, message: str) -> str:
        """The child's last stderr line as the failure quotes it (``scope`` as
        :class:`_Failure`'s ``stderr``): ``: <line>`` for a death (or a note that there was
        none), `` (stderr: <line>)`` for a line written during the failed call that the message
        does not already hold, else nothing. Call before stop() closes the pipe."""
        if scope == "never":
            return ""
        if self._finalizer.alive:
            self._drain_stderr()
        tail = bytes(self._tail)
        if scope == "call":
            tail = tail[len(tail) - min(len(tail), self._err_bytes - self._err_mark):]
        lines = [s.strip() for s in tail.decode("utf-8", "replace").splitlines() if s.strip()]
        if not lines:
            return " (nothing on stderr)" if scope == "always" else ""
        last = lines[-1]
        shown = f"{last[:300]}{'...' if len(last) > 300 else ''}"
        if scope == "always":
            return f": {shown}"
        return "" if last in message else f" (stderr: {shown})"


class SubprocessModel:
    """A model whose ``step`` and ``observe`` run in a child process (module docstring).

    Parameters
    ----------
    command : list of str
        The program and its arguments (``model.command``).
    params : mapping, optional
        Sent to the child as JSON in the handshake (``model.params``).
    timeout_s : float, optional
        Longest wait for any one reply of the child, the handshake included; default
        :data:`DEFAULT_TIMEOUT_S`.
    base_dir : str, optional
        The config file's directory: a relative program path is resolved there and the child
        runs there. None: the working directory.

    Attributes
    ----------
    n_x, n_u, n_y : int
    dt : float
        From the handshake, as are the optional metadata the child gives (``coords``,
        ``u_lower``, ``input_names``, ...; docs/models.md "Optional attributes").
    pid : int or None
        The running child's process id.
    """

    def __init__(self, command: Sequence[str], params: Mapping[str, Any] | None = None,
                 timeout_s: float | None = None, base_dir: str | None = None) -> None:
        if isinstance(command, (str, bytes)) or not command or not all(isinstance(a, str) and a for a in command):
            raise ModelError(f"{_KEY}: must be a non-empty list of non-empty strings, got {command!r}")
        self.command = list(command)
        self.params = dict(params or {})
        self.timeout_s = DEFAULT_TIMEOUT_S if timeout_s is None else float(timeout_s)
        if not (self.timeout_s > 0 and math.isfinite(self.timeout_s)):
            raise ModelError(f"model.timeout_s: must be a positive number of seconds, got {timeout_s!r}")
        self.base_dir = base_dir
        try:
            self._hello = json.dumps(self.params, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()
        except (TypeError, ValueError) as err:
            raise ModelError(f"model.params: cannot be sent to the simulator as JSON ({err})") from None
        self._argv = resolve_command(self.command, base_dir)
        self._cwd = base_dir or os.getcwd()
        self._lock = threading.Lock()
        self._child: _Child | None = None
        self._dims: tuple | None = None
        self._start()

    def __reduce__(self):
        """Pickling sends the spec, never the pipes: the copy starts a child of its own."""
        return (type(self), (self.command, self.params, self.timeout_s, self.base_dir))

    def __repr__(self) -> str:
        return f"SubprocessModel({self.command!r}, pid={self.pid})"

    @property
    def pid(self) -> int | None:
        child = self._child
        return child.pid if child is not None and child.alive() else None

    # -- the child's lifetime ------------------------------------------------------------------

    def _start(self) -> None:
        child = _Child(self._argv, self._cwd, self.timeout_s)
        header = HEADER.pack(MAGIC, Msg.HELLO, len(self._hello), PROTOCOL_VERSION)
        (a, b), payload = child.exchange([header, self._hello], Msg.READY, 0, None, "the handshake (HELLO)")
        try:
            self._ready(a, b, payload)
        except ModelError:
            child.stop(graceful=False)
            raise
        self._child = child

    def _ready(self, a: int, b: int, payload: bytearray) -> None:
        """Read the READY frame: dimensions, metadata, the initial state and coords."""
        bad = f"{_KEY}: the simulator's handshake (READY)"
        try:
            meta = json.loads(bytes(payload[:a]).decode("utf-8"))
        except (UnicodeDecodeError, ValueError) as err:
            raise ModelError(f"{bad} is not valid UTF-8 JSON ({err})") from None
        if not isinstance(meta, dict):
            raise ModelError(f"{bad}: expected a JSON object, got {type(meta).__name__}")
        missing = [k for k in REQUIRED_KEYS if k not in meta]
        if missing:
            raise ModelError(f"{bad} lacks {', '.join(missing)} (it must give {', '.join(REQUIRED_KEYS)})")
        unknown = sorted(set(meta) - set(REQUIRED_KEYS) - set(OPTIONAL_KEYS))
        if unknown:
            raise ModelError(f"{bad} has unknown keys {', '.join(unknown)} "
                             f"(known: {', '.join(REQUIRED_KEYS + OPTIONAL_KEYS)})")
        n_x = meta["n_x"]  # what the float64 count is checked against; CheckedModel checks the rest
        if isinstance(n_x, bool) or not isinstance(n_x, int) or not 0 < n_x < _U32:
            raise ModelError(f"{bad}: n_x must be a positive integer, got {n_x!r}")
        n_w = self._protocol(meta, bad)
        dims = (n_x, meta["n_u"], meta["n_y"], meta["dt"], n_w)
        if self._dims is not None and dims != self._dims:
            raise ModelError(f"{bad}: a restarted simulator gives n_x, n_u, n_y, dt, n_w = {dims}, "
                             f"the first gave {self._dims}")
        coords_dim = meta.get("coords_dim", 0)
        if isinstance(coords_dim, bool) or not isinstance(coords_dim, int) or coords_dim < 0:
            raise ModelError(f"{bad}: coords_dim must be an integer >= 0, got {coords_dim!r}")
        if b != n_x * (1 + coords_dim):
            raise ModelError(f"{bad} is followed by {b} float64, expected n_x (1 + coords_dim) = "
                             f"{n_x * (1 + coords_dim)} (the initial state, then the coords)")
        values = np.frombuffer(payload, dtype="<f8", count=b, offset=a).astype(np.float64)
        self.n_x, self.n_u, self.n_y, self.dt = dims[:4]  # CheckedModel checks n_u, n_y and dt
        if n_w is not None:  # a model without disturbance channels has no attribute n_w
            self.n_w = n_w
        self._x0 = values[:n_x]
        if coords_dim:
            self.coords = values[n_x:] if coords_dim == 1 else values[n_x:].reshape(n_x, coords_dim)
        for key in OPTIONAL_KEYS:  # as given (CheckedModel validates them), but for what JSON cannot say
            value = meta.get(key)
            if value is None or key in ("coords_dim", "n_w", "protocol"):
                continue
            if key in ("u_lower", "u_upper") and isinstance(value, list):  # JSON has no infinity: null is unbounded
                value = [(-math.inf if key == "u_lower" else math.inf) if v is None else v for v in value]
            elif key == "default_cost":  # a method in the plugin interface (CheckedModel copies what it returns)
                if not isinstance(value, dict):
                    raise ModelError(f"{bad}: default_cost must be a JSON object of cost keys, got {value!r}")
                value = lambda cost=value: cost
            setattr(self, key, value)
        self._dims = dims

    @staticmethod
    def _protocol(meta: dict, bad: str) -> int | None:
        """READY's version keys: ``n_w`` (version 2's disturbance channels) or None (version 1)."""
        version = meta.get("protocol", 1)
        if isinstance(version, bool) or version not in PROTOCOL_VERSIONS:
            raise ModelError(f"{bad}: protocol must be one of {', '.join(map(str, PROTOCOL_VERSIONS))} "
                             f"(the version the simulator speaks), got {version!r}")
        if "n_w" not in meta or meta["n_w"] is None:
            return None
        n_w = meta["n_w"]
        if isinstance(n_w, bool) or not isinstance(n_w, int) or not 0 < n_w < _U32:
            raise ModelError(f"{bad}: n_w must be a positive integer (the disturbance channels of "
                             f"STEP's W rows, protocol version 2), got {n_w!r}")
        if meta.get("protocol", 2) != 2:
            raise ModelError(f"{bad}: n_w = {n_w} needs protocol version 2 (STEP with W rows), "
                             f"but the simulator declares protocol {version}")
        return n_w

    def _live_child(self) -> _Child:
        child = self._child
        if child is not None and child.owner != os.getpid():
            child.abandon()  # inherited through fork: the parent's, not ours
            child = self._child = None
        if child is None or not child.alive():
            self._start()
            child = self._child
        return child

    def close(self) -> None:
        """Stop the child (BYE, then kill after a grace period) and reap it. A later call starts a new one."""
        with self._lock:
            child, self._child = self._child, None
            if child is not None:
                if child.owner == os.getpid():
                    child.stop(graceful=True)
                else:
                    child.abandon()

    def __enter__(self) -> "SubprocessModel":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # -- the black box ---------------------------------------------------------------------------

    def initial_state(self) -> np.ndarray:
        return self._x0.copy()

    def step(self, x: np.ndarray, u: np.ndarray, k: int, w: np.ndarray | None = None) -> np.ndarray:
        """``(B, n_x), (B, n_u) -> (B, n_x)`` by one STEP exchange; ``w`` ``(B, n_w)`` (None:
        zeros) for a version-2 child that declared ``n_w``."""
        check_step_args(_KEY, x, u, self.n_x, self.n_u)
        B = x.shape[0]
        n_w = getattr(self, "n_w", None)
        if n_w is None and w is not None:
            raise ModelError(f"{_KEY}: step was given a disturbance w, but the simulator declared no n_w")
        if n_w is not None:
            if w is None:
                w = np.zeros((B, n_w), dtype="<f8")
            elif np.shape(w) != (B, n_w):
                raise ModelError(f"{_KEY}: step expects w (B, {n_w}), got {np.shape(w)}")
        if not 0 <= k < _U32 or B >= _U32:
            raise ModelError(f"{_KEY}: step(k={k}) with B = {B} does not fit the protocol's uint32 fields")
        if B == 0:
            return np.empty((0, self.n_x))
        x = np.ascontiguousarray(x, dtype="<f8")
        u = np.ascontiguousarray(u, dtype="<f8")
        out = np.empty((B, self.n_x), dtype="<f8")
        with self._lock:
            frames = [HEADER.pack(MAGIC, Msg.STEP, B, k), u, x] if n_w is None else \
                [HEADER.pack(MAGIC, Msg.STEP, B, k), u, np.ascontiguousarray(w, dtype="<f8"), x]
            self._live_child().exchange(frames, Msg.STATE, B, out, f"step(k={k})")
        return out

    def observe(self, x: np.ndarray) -> np.ndarray:
        """``(B, n_x) -> (B, n_y)`` by one OBSERVE exchange."""
        if np.ndim(x) != 2 or np.shape(x)[1] != self.n_x:
            raise ModelError(f"{_KEY}: observe expects x (B, {self.n_x}), got {np.shape(x)}")
        B = x.shape[0]
        if B == 0:
            return np.empty((0, self.n_y))
        x = np.ascontiguousarray(x, dtype="<f8")
        out = np.empty((B, self.n_y), dtype="<f8")
        with self._lock:  # the time of the state is named by CheckedModel, which knows it
            self._live_child().exchange([HEADER.pack(MAGIC, Msg.OBSERVE, B, 0), x], Msg.OUTPUT, B, out, "observe(x)")
        return out
