"""A simulator in Python that speaks soc's stdin/stdout protocol, written from the spec in docs/models.md.

Run as ``[sys.executable, path/to/proto_server.py]`` (a ``model.command``). It frames its own
messages with ``struct`` and does not use soc_cli's protocol code, so the tests check the
framework against an independent reading of the spec. ``params`` choose the model it serves:

- ``{"model": "linear", ...}``: tests/plugins/linear.py's LinearChain with the other params;
- ``{"model": "heat1d", ...}``: soc's built-in Heat1D with the other params and its metadata
  (the reference the C example is held to). With ``disturbance_channels`` it speaks protocol
  version 2: READY declares ``"protocol": 2`` and ``n_w``, and every STEP brings W (B, n_w)
  between U and X.

Misbehaviour for the tests comes from the environment, so that a config (and the freshness of
its artifacts) stays the same: ``SOC_TEST_MISBEHAVE`` is JSON ``{"at": "hello" | "step" |
"observe", "k": K (step only; default any), "after": N (that many such calls answered first),
"min_rows": R (step only: calls of fewer rows are answered),
"how": ...}`` with ``how`` one of exit3, exit0, segv, hang, garbage, error, rows, nan,
close_stdout, stderr_flood (answers correctly after 1 MiB on stderr), and for the handshake
also missing_key (n_y), unknown_key (colour), bad_count (one float64 too many after READY's
JSON), zero_n_y, bad_n_w (READY declares n_w = 0). ``SOC_TEST_PID_DIR``: write a file named by the process id there.
``SOC_TEST_STREAM=1``: answer STEP row by row while still reading it (a simulator that never
holds the whole batch).
"""

from __future__ import annotations

import json
import os
import signal
import struct
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))  # the repository: tests.plugins

import numpy as np  # noqa: E402


def import_heat1d():
    """soc_cli.models.heat1d without soc_cli's package init (the stages, matplotlib, ...): the
    child starts in a fraction of a second. Only for this helper: it needs no more of soc_cli."""
    import importlib
    import importlib.util

    if "soc_cli" not in sys.modules:
        spec = importlib.util.spec_from_file_location("soc_cli", ROOT / "soc_cli" / "__init__.py",
                                                      submodule_search_locations=[str(ROOT / "soc_cli")])
        sys.modules["soc_cli"] = importlib.util.module_from_spec(spec)  # registered, never executed
    return importlib.import_module("soc_cli.models.heat1d")

HELLO, READY, STEP, STATE, OBSERVE, OUTPUT, BYE, ERROR = 1, 2, 3, 4, 5, 6, 7, 9
stdin = sys.stdin.buffer
stdout = sys.stdout.buffer


def read(n: int) -> bytes:
    data = b""
    while len(data) < n:
        chunk = stdin.read(n - len(data))
        if not chunk:
            sys.exit(0)  # soc went away
        data += chunk
    return data


def send(kind: int, a: int, b: int, *payload: bytes) -> None:
    stdout.write(b"SOCP" + struct.pack("<III", kind, a, b) + b"".join(payload))
    stdout.flush()


def serve_model(params: dict):
    params = dict(params)
    kind = params.pop("model", "linear")
    meta: dict = {}
    coords = None
    if kind == "linear":
        from tests.plugins.linear import LinearChain

        model = LinearChain(**params)
    elif kind == "heat1d":
        model = import_heat1d().Heat1D(**params)
        coords = model.coords
        meta = {"coords_dim": 1, "coords_unit": model.coords_unit, "state_name": model.state_name,
                "state_unit": model.state_unit, "input_name": model.input_name,
                "u_lower": model.u_lower.tolist(), "u_upper": model.u_upper.tolist(),
                "input_names": model.input_names, "output_names": model.output_names,
                "default_cost": model.default_cost()}
        if model.n_w is not None:  # protocol version 2: STEP brings W
            meta.update({"protocol": 2, "n_w": model.n_w})
    else:
        raise ValueError(f"unknown model {kind!r}")
    return model, meta, coords


class Misbehave:
    def __init__(self) -> None:
        spec = json.loads(os.environ.get("SOC_TEST_MISBEHAVE") or "{}")
        self.at, self.k, self.after, self.how = spec.get("at"), spec.get("k"), spec.get("after", 0), spec.get("how")
        self.min_rows = spec.get("min_rows", 0)
        self.calls = 0

    def due(self, at: str, k: int | None = None, rows: int = 0) -> str | None:
        if self.how is None or at != self.at or (self.k is not None and k != self.k) or rows < self.min_rows:
            return None
        self.calls += 1
        return self.how if self.calls > self.after else None


def act(how: str, where: str, n_rows: int, width: int) -> bool:
    """Misbehave as ``how``; True when the caller should still answer normally."""
    if how == "exit3":
        print(f"proto_server: solver blew up during {where}", file=sys.stderr, flush=True)
        sys.exit(3)
    if how == "exit0":
        sys.exit(0)
    if how == "segv":
        os.kill(os.getpid(), signal.SIGSEGV)
    if how == "hang":
        print(f"proto_server: thinking hard about {where}", file=sys.stderr, flush=True)
        time.sleep(3600)
    if how == "garbage":
        stdout.write(b"Hello from the simulator! x = 1.0\n")
        stdout.flush()
        time.sleep(3600)
    if how == "error":
        text = f"negative density in cell 3 during {where}".encode()
        send(ERROR, len(text), 0, text)
        time.sleep(3600)
    if how == "rows":
        send(STATE if where.startswith("step") else OUTPUT, n_rows - 1, 0, np.zeros((n_rows - 1) * width).tobytes())
        time.sleep(3600)
    if how == "close_stdout":
        os.close(1)
        time.sleep(3600)
    if how == "stderr_flood":
        for _ in range(1024):
            sys.stderr.write("x" * 1023 + "\n")
        sys.stderr.write("proto_server: flood done\n")
        sys.stderr.flush()
        return True
    return how == "nan"


def main() -> None:
    if os.environ.get("SOC_TEST_PID_DIR"):
        (Path(os.environ["SOC_TEST_PID_DIR"]) / str(os.getpid())).write_text("")
    misbehave = Misbehave()
    magic, kind, a, b = struct.unpack("<4sIII", read(16))
    assert magic == b"SOCP" and kind == HELLO and b == 1, (magic, kind, b)
    params = json.loads(read(a).decode())
    how = misbehave.due("hello")
    if how in ("exit3", "exit0", "hang", "garbage"):
        act(how, "the handshake", 0, 0)
    try:
        model, meta, coords = serve_model(params)
    except Exception as err:  # e.g. an unknown parameter: tell soc in an ERROR frame
        text = f"cannot build the model: {type(err).__name__}: {err}".encode()
        send(ERROR, len(text), 0, text)
        return
    if how == "error":
        text = b"licence server unreachable"
        send(ERROR, len(text), 0, text)
        return
    n_x, n_u, n_y = model.n_x, model.n_u, model.n_y
    head = {"n_x": n_x, "n_u": n_u, "n_y": n_y, "dt": model.dt, **meta}
    if how == "missing_key":
        del head["n_y"]
    if how == "unknown_key":
        head["colour"] = "red"
    if how == "zero_n_y":
        head["n_y"] = 0
    if how == "bad_n_w":
        head.update({"protocol": 2, "n_w": 0})
    n_w = head.get("n_w") or 0
    values = np.concatenate([model.initial_state(), [] if coords is None else coords]).astype("<f8")
    text = json.dumps(head).encode()
    send(READY, len(text), values.size + (1 if how == "bad_count" else 0), text, values.tobytes(),
         b"\0" * 8 if how == "bad_count" else b"")
    stream = os.environ.get("SOC_TEST_STREAM") == "1"
    while True:
        magic, kind, a, b = struct.unpack("<4sIII", read(16))
        assert magic == b"SOCP", magic
        if kind == BYE:
            return
        if kind == STEP:
            where = f"step(k={b})"
            how = misbehave.due("step", b, a)
            if how and not act(how, where, a, n_x):
                continue
            u = np.frombuffer(read(8 * a * n_u), dtype="<f8").reshape(a, n_u)  # U comes first
            w = np.frombuffer(read(8 * a * n_w), dtype="<f8").reshape(a, n_w) if n_w else None  # then W (v2)
            wargs = (lambda i, j: (w[i:j],)) if n_w else (lambda i, j: ())
            if stream:  # one row of X in, one row of X' out
                stdout.write(b"SOCP" + struct.pack("<III", STATE, a, 0))
                for i in range(a):
                    row = np.frombuffer(read(8 * n_x), dtype="<f8")[None, :]
                    stdout.write(np.asarray(model.step(row, u[i : i + 1], b, *wargs(i, i + 1)), dtype="<f8").tobytes())
                stdout.flush()
                continue
            x = np.frombuffer(read(8 * a * n_x), dtype="<f8").reshape(a, n_x)
            out = np.array(model.step(x, u, b, *wargs(0, a)), dtype="<f8")
            if how == "nan":
                out[:, 0] = np.nan
            send(STATE, a, 0, out.tobytes())
        elif kind == OBSERVE:
            how = misbehave.due("observe")
            if how and not act(how, "observe", a, n_y):
                continue
            x = np.frombuffer(read(8 * a * n_x), dtype="<f8").reshape(a, n_x)
            out = np.array(model.observe(x), dtype="<f8")
            if how == "nan":
                out[:, 0] = np.nan
            send(OUTPUT, a, 0, out.tobytes())
        else:
            raise SystemExit(f"proto_server: unexpected message type {kind}")


if __name__ == "__main__":
    main()
