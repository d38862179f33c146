"""What CheckedModel does at the model boundary, through the CLI where a user meets it: dtypes
(float32 accepted and its precision used by identify; others refused), the layout of what a
model returns, read-only inputs, determinism, the model's seconds, long lists elided, and which
stderr line a command child's failure quotes."""

from __future__ import annotations

import sys
import textwrap
from pathlib import Path

import h5py
import numpy as np
import pytest

from soc_cli.errors import ModelError, elide
from soc_cli.models import build_model
from tests.clirun import invoke, stderr_of, write_yaml

# A stable chain x' = A x + B u, y = C x (known matrices), with variants chosen by ``kind``.
PLUGIN = '''
import numpy as np


class Chain:
    def __init__(self, kind="plain", n=6, stochastic=None, sensors=None):
        rng = np.random.default_rng(0)
        self.kind = kind
        self.n_x, self.n_u, self.n_y, self.dt = n, 1, 2, 0.1
        self.A = 0.9 * np.eye(n) + 0.05 * np.diag(np.ones(n - 1), -1)
        self.B = rng.standard_normal((n, 1)) * 0.3
        self.C = rng.standard_normal((2, n)) * 0.5
        if stochastic is not None:
            self.stochastic = stochastic
        self._rng = np.random.default_rng(1)
        self.dtype = {"float32": np.float32, "int64": np.int64, "bool": np.bool_, "complex128": np.complex128,
                      "float16": np.float16, "object": object}.get(kind, np.float64)

    def initial_state(self):
        return np.linspace(1.0, 2.0, self.n_x).astype(self.dtype if self.kind == "float32" else float)

    def step(self, x, u, k):
        if self.kind == "writes_x":
            x *= 0.9
            return x + u @ self.B.T
        if self.kind == "writes_u":
            u += 1.0
        out = x @ self.A.T + u @ self.B.T
        if self.kind == "noisy":
            out = out + 1e-9 * self._rng.standard_normal(out.shape)
        if self.kind == "fortran":
            out = np.asfortranarray(out)
        return out.astype(self.dtype) if self.dtype is not np.float64 else out

    def observe(self, x):
        y = x @ self.C.T
        if self.kind == "fortran":
            y = np.asfortranarray(y)
        return y.astype(np.float32) if self.kind == "float32" else y


def make(**params):
    return Chain(**params)
'''


def config(tmp_path: Path, name: str = "cfg", identify: dict | None = None, **params) -> Path:
    """A small config of the chain plugin (``params`` to its factory) beside the plugin file."""
    (tmp_path / "chain.py").write_text(textwrap.dedent(PLUGIN))
    data = {
        "model": {"factory": "chain.py:make", "params": params},
        "horizon": {"steps": 12},
        "cost": {},
        "noise": {"process_cov": 0.01, "measurement_cov": 0.01, "initial_cov": 0.0},
        "optimize": {"max_iter": 3, "ensemble_size": 8, "seed": 0},
        "identify": {"p": 4, "q": 4, **(identify or {})},
        "evaluate": {"runs": 20, "seed": 1, "controllers": ["closed_loop", "open_loop"]},
    }
    return write_yaml(tmp_path / f"{name}.yaml", data)


def one_line_error(result) -> str:
    err = stderr_of(result).strip()
    assert result.exit_code == 2, (result.exit_code, err)
    assert "Traceback" not in err
    return err.splitlines()[-1]


def datasets(run_dir: Path) -> dict[str, np.ndarray]:
    out = {}
    for path in sorted(run_dir.glob("*.h5")):
        with h5py.File(path, "r") as fh:
            fh.visititems(lambda k, v: out.__setitem__(f"{path.name}:{k}", v[()]) if isinstance(v, h5py.Dataset) else None)
    return out


# -- dtypes ----------------------------------------------------------------------------------------


def test_float32_is_accepted_and_scales_the_roundoff_floor(tmp_path):
    """The floor is eps * max|y| / impulse * sqrt(p n_y q n_u) times the safety: 100 with
    float64's eps, 1 with float32's (recomputed here from rom.h5's own y_nominal)."""
    for kind in ("plain", "float32"):
        result = invoke("run", "--config", config(tmp_path, kind, kind=kind), "--run-dir", tmp_path / kind)
        assert result.exit_code == 0, stderr_of(result)
    with h5py.File(tmp_path / "float32" / "rom.h5") as f32, h5py.File(tmp_path / "plain" / "rom.h5") as f64:
        assert f32.attrs["model_precision"] == "float32" and f64.attrs["model_precision"] == "float64"
        for fh, eps, safety in ((f32, 2.0**-23, 1.0), (f64, 2.0**-52, 100.0)):
            y_scale = np.abs(fh["y_nominal"][()]).max()
            expected = safety * eps * y_scale / 0.01 * np.sqrt(4 * 2 * 4 * 1)
            assert fh.attrs["roundoff_floor"] == pytest.approx(expected, rel=1e-12)
            assert fh.attrs["model_eps"] == eps
        # the float32 outputs' round-off (~eps32 max|y| / impulse relative) bounds the Markov error
        assert f32.attrs["markov_rel_error"] < 1e-2
    # the run said so (identify's line)
    result = invoke("identify", "--config", tmp_path / "float32.yaml", "--run-dir", tmp_path / "float32", "--force")
    assert "the model returns float32 (eps 1.2e-07)" in stderr_of(result) + result.output
    assert "a larger identify.impulse lowers it" in stderr_of(result) + result.output


@pytest.mark.parametrize("kind", ["int64", "bool", "complex128", "float16", "object"])
def test_other_dtypes_are_refused_naming_the_call(tmp_path, kind):
    result = invoke("optimize", "--config", config(tmp_path, kind=kind), "--run-dir", tmp_path / "run")
    line = one_line_error(result)
    assert "step(x, u, k=0)" in line and f"returned dtype {np.dtype(kind if kind != 'bool' else bool)}" in line
    assert "expected float64 (or float32" in line
    assert not (tmp_path / "run" / "nominal.h5").exists()


# -- layout ------------------------------------------------------------------------------------------


def test_fortran_ordered_outputs_give_the_bits_of_c_ordered_ones(tmp_path):
    for kind in ("plain", "fortran"):
        result = invoke("run", "--config", config(tmp_path, kind, kind=kind), "--run-dir", tmp_path / kind)
        assert result.exit_code == 0, stderr_of(result)
    c, f = datasets(tmp_path / "plain"), datasets(tmp_path / "fortran")
    assert len(c) >= 20 and c.keys() == f.keys()
    for name in c:
        assert c[name].tobytes() == f[name].tobytes(), name


def test_checked_outputs_are_c_contiguous_and_owned(tmp_path):
    (tmp_path / "chain.py").write_text(textwrap.dedent(PLUGIN))
    m = build_model({"factory": "chain.py:make", "params": {"kind": "fortran"}}, base_dir=tmp_path)
    x = np.tile(m.initial_state(), (5, 1))
    for out in (m.step(x, np.zeros((5, 1)), 0), m.observe(x)):
        assert out.flags.c_contiguous and out.flags.writeable and not np.shares_memory(out, x)
    np.testing.assert_array_equal(m.observe(x), x @ m.inner.C.T)


# -- read-only inputs -----------------------------------------------------------------------------------


@pytest.mark.parametrize("kind, name", [("writes_x", "x"), ("writes_u", "u")])
def test_a_write_into_an_input_is_the_models_bug(tmp_path, kind, name):
    result = invoke("optimize", "--config", config(tmp_path, kind=kind), "--run-dir", tmp_path / "run")
    line = one_line_error(result)
    assert f"step() wrote into its input {name} at k=0; it must return a new array" in line
    assert "chain.py:make" in line


def test_inputs_are_read_only_views_not_copies(tmp_path):
    seen = {}

    class Spy:
        n_x, n_u, n_y, dt = 3, 1, 1, 0.1

        def initial_state(self):
            return np.zeros(3)

        def step(self, x, u, k):
            seen["x"] = x
            return x + u

        def observe(self, x):
            return x[:, :1].copy()

    from soc_cli.models import CheckedModel

    m = CheckedModel(Spy(), "spy")
    x, u = np.ones((4, 3)), np.ones((4, 1))
    m.step(x, u, 0)
    assert not seen["x"].flags.writeable and np.shares_memory(seen["x"], x) and x.flags.writeable


# -- determinism -------------------------------------------------------------------------------------


def test_a_model_that_is_not_deterministic_is_refused(tmp_path):
    result = invoke("optimize", "--config", config(tmp_path, kind="noisy"), "--run-dir", tmp_path / "run")
    line = one_line_error(result)
    assert "model chain.py:make is not deterministic: two identical step() calls at k=0 differ by" in line
    assert "declare stochastic = True if it draws its own noise" in line


def test_a_declared_stochastic_model_is_not_checked(tmp_path):
    result = invoke("optimize", "--config", config(tmp_path, kind="noisy", stochastic=True), "--run-dir", tmp_path / "run")
    assert result.exit_code == 0, stderr_of(result)
    (tmp_path / "chain.py").write_text(textwrap.dedent(PLUGIN))
    assert build_model({"factory": "chain.py:make", "params": {"stochastic": True}}, base_dir=tmp_path).stochastic
    assert not build_model({"factory": "chain.py:make"}, base_dir=tmp_path).stochastic


def test_stochastic_must_be_a_bool(tmp_path):
    result = invoke("optimize", "--config", config(tmp_path, stochastic="yes"), "--run-dir", tmp_path / "run")
    assert "optional attribute stochastic must be True or False" in one_line_error(result)


def test_the_first_step_is_repeated_once_only(tmp_path):
    calls = []

    class Counter:
        n_x, n_u, n_y, dt = 2, 1, 1, 0.1

        def initial_state(self):
            return np.zeros(2)

        def step(self, x, u, k):
            calls.append(k)
            return x + u

        def observe(self, x):
            return x[:, :1] * 1.0

    from soc_cli.models import CheckedModel

    m = CheckedModel(Counter(), "counter")
    for k in range(3):
        m.step(np.zeros((2, 2)), np.ones((2, 1)), k)
    assert calls == [0, 0, 1, 2]


class _OwnBuffer:
    """A model that writes every step into one buffer of its own (soc's copy of it is the
    result only when the buffer is read-only; here it is not). ``drift``: each call adds a
    little more, so two identical calls differ."""

    n_x, n_u, n_y, dt = 3, 1, 1, 0.1

    def __init__(self, drift=0.0):
        self.drift, self.calls, self.buffer = drift, 0, None

    def initial_state(self):
        return np.zeros(3)

    def step(self, x, u, k):
        self.calls += 1
        if self.buffer is None or self.buffer.shape != x.shape:
            self.buffer = np.empty(x.shape)
        np.add(x, u, out=self.buffer)
        self.buffer += self.drift * self.calls
        return self.buffer

    def observe(self, x):
        return x[:, :1] * 1.0


def test_a_model_that_returns_one_buffer_is_checked_by_its_bits():
    """The repeat overwrites the first result: the two are compared by their sha256."""
    from soc_cli.models import CheckedModel

    m = CheckedModel(_OwnBuffer(), "own")
    out = m.step(np.zeros((2, 3)), np.ones((2, 1)), 0)
    np.testing.assert_array_equal(out, np.ones((2, 3)))
    m = CheckedModel(_OwnBuffer(drift=1e-12), "own")
    with pytest.raises(ModelError, match=r"model own is not deterministic: two identical step\(\) calls at k=0 "
                                         r"differ \(the model wrote both into one buffer of its own"):
        m.step(np.zeros((2, 3)), np.ones((2, 1)), 0)


def test_a_non_deterministic_model_is_told_by_how_much():
    from soc_cli.models import CheckedModel

    class Fresh(_OwnBuffer):
        def step(self, x, u, k):
            self.calls += 1
            return x + u + self.drift * self.calls

    m = CheckedModel(Fresh(drift=1e-9), "fresh")
    with pytest.raises(ModelError, match=r"differ by up to 1e-09 \(relative 1e-09\)"):
        m.step(np.zeros((2, 3)), np.ones((2, 1)), 0)
    CheckedModel(Fresh(), "fresh").step(np.zeros((2, 3)), np.ones((2, 1)), 0)     # no drift: accepted


# -- the model's seconds -----------------------------------------------------------------------------


def test_model_seconds_counts_the_time_inside_step_and_observe():
    import time

    from soc_cli.executors import Executor
    from soc_cli.models import CheckedModel

    class Slow:
        n_x, n_u, n_y, dt = 2, 1, 1, 0.1

        def initial_state(self):
            return np.zeros(2)

        def step(self, x, u, k):
            time.sleep(0.02)
            return x + u

        def observe(self, x):
            time.sleep(0.03)
            return x[:, :1] * 1.0

    m = CheckedModel(Slow(), "slow")
    assert m.model_seconds == 0.0
    m.step(np.zeros((1, 2)), np.ones((1, 1)), 0)      # and its repeat (the determinism check)
    mark = m.model_seconds
    assert mark >= 0.04
    m.observe(np.zeros((1, 2)))
    assert 0.03 <= m.seconds_since(mark) < 0.03 + 0.5
    assert Executor(m).model_seconds() == m.model_seconds


def test_workers_model_seconds_come_back(tmp_path):
    from soc_cli.executors import ProcessExecutor, step_rows

    model = build_model({"name": "heat1d", "params": {"n": 20}})
    with ProcessExecutor(model, workers=2, chunk=1) as ex:
        x = np.tile(model.initial_state(), (2, 1))
        parts = list(ex.map(step_rows, [(x[:1], np.zeros((1, model.n_u)), 0), (x[1:], np.zeros((1, model.n_u)), 0)]))
        assert len(parts) == 2 and parts[0].shape == (1, 20)
        assert model.model_seconds == 0.0 and ex.model_seconds() > 0.0


# -- long lists elided ----------------------------------------------------------------------------------


def test_elide():
    assert elide(list(range(900))) == "[0, 1, 2, 3, 4, 5, ..., 897, 898, 899] (900 values)"
    assert elide([1.5, 2.0]) == "[1.5, 2.0]" and elide(np.arange(3.0)) == "[0.0, 1.0, 2.0]"
    assert elide({"a": np.zeros(20)}) == "{'a': [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, ..., 0.0, 0.0, 0.0] (20 values)}"


def test_config_errors_elide_a_long_list(tmp_path):
    path = config(tmp_path)
    text = path.read_text().replace("steps: 12", "steps: [" + ", ".join(str(i) for i in range(900)) + "]")
    path.write_text(text)
    line = one_line_error(invoke("optimize", "--config", path, "--run-dir", tmp_path / "run"))
    assert "horizon.steps" in line and "(900 values)" in line and len(line) < 400


def test_inspect_elides_a_long_list_in_the_config(tmp_path):
    result = invoke("optimize", "--config", config(tmp_path, sensors=list(range(900))), "--run-dir", tmp_path / "run")
    assert result.exit_code == 0, stderr_of(result)
    result = invoke("inspect", tmp_path / "run" / "nominal.h5")
    assert result.exit_code == 0, stderr_of(result)
    assert "sensors: '[0, 1, 2, 3, 4, 5, ..., 897, 898, 899] (900 values)'" in result.output
    assert len(result.output.splitlines()) < 200


# -- the identify refusal's hint -------------------------------------------------------------------------


def test_max_markov_error_hint_names_the_order_cap(tmp_path):
    invoke("optimize", "--config", config(tmp_path, identify={"order": 1, "max_markov_error": 1e-12}),
           "--run-dir", tmp_path / "run")
    line = one_line_error(invoke("identify", "--config", tmp_path / "cfg.yaml", "--run-dir", tmp_path / "run"))
    assert "the order is capped at identify.order = 1: raise the cap (or set auto)" in line


# -- a command child's stderr ------------------------------------------------------------------------

CHILD = r'''
import json, struct, sys, time
import numpy as np
H = struct.Struct("<4sIII")
inp, out = sys.stdin.buffer, sys.stdout.buffer
def read(n):
    b = b""
    while len(b) < n:
        c = inp.read(n - len(b))
        if not c:
            sys.exit(0)
        b += c
    return b
def send(kind, a, b, *parts):
    out.write(H.pack(b"SOCP", kind, a, b) + b"".join(parts)); out.flush()
_, _, a, _ = H.unpack(read(16)); how = json.loads(read(a))["how"]
meta = json.dumps({"n_x": 2, "n_u": 1, "n_y": 1, "dt": 0.1}).encode()
send(2, len(meta), 2, meta, np.zeros(2).tobytes())
while True:
    _, kind, B, k = H.unpack(read(16))
    if kind == 7:
        sys.exit(0)
    if kind == 3:
        u = np.frombuffer(read(8 * B), "<f8"); x = np.frombuffer(read(16 * B), "<f8").reshape(B, 2)
        if k == 0:
            print("progress: step 0 done", file=sys.stderr, flush=True)
        if k == 1 and how == "hang":
            time.sleep(60)
        if k == 1 and how == "error":
            print("cell 3 went negative", file=sys.stderr, flush=True)
            text = b"step failed"; send(9, len(text), 0, text); time.sleep(60)
        send(4, B, 0, (x + u[:, None]).astype("<f8").tobytes())
    elif kind == 5:
        x = np.frombuffer(read(16 * B), "<f8").reshape(B, 2); send(6, B, 0, x[:, :1].astype("<f8").tobytes())
'''


@pytest.mark.parametrize("how, quoted, not_quoted", [
    ("hang", None, "progress: step 0 done"),          # a healthy line from an earlier call
    ("error", "(stderr: cell 3 went negative)", "progress"),   # a line written during the failed call
])
def test_a_child_failure_quotes_only_its_related_stderr(tmp_path, how, quoted, not_quoted):
    (tmp_path / "child.py").write_text(CHILD)
    m = build_model({"command": [sys.executable, "child.py"], "params": {"how": how}, "timeout_s": 1.0},
                    base_dir=tmp_path)
    x = np.zeros((1, 2))
    m.step(x, np.ones((1, 1)), 0)
    with pytest.raises(ModelError) as info:
        m.step(x, np.ones((1, 1)), 1)
    text = str(info.value)
    assert "step(k=1)" in text and not_quoted not in text
    if quoted:
        assert quoted in text
    m.inner.close()
