"""Protocol version 2 (``model.command`` with disturbance channels): the child declares ``n_w``
in READY and every STEP carries W. Truth: the built-in heat1d with ``disturbance_channels``
(bitwise for the Python client, which runs the same kernel; to rounding for the C example) and
the pipeline's artifacts made in-process; version-1 children keep working as before."""

from __future__ import annotations

import copy
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from soc_cli import build_model, load_artifact
from soc_cli.errors import ModelError
from soc_cli.models import tridiag
from tests.clirun import invoke, stderr_of, write_yaml

ROOT = Path(__file__).resolve().parents[1]
PY = [sys.executable, str(ROOT / "tests" / "plugins" / "proto_server.py")]
PARAMS = {"n": 14, "disturbance_channels": 3}


@pytest.fixture(autouse=True)
def clean_env(monkeypatch):
    for name in ("SOC_TEST_MISBEHAVE", "SOC_TEST_STREAM", "SOC_TEST_PID_DIR"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("SOC_KERNEL", "lapack")  # the Python child's kernel (no numba to import there)


@pytest.fixture(scope="module")
def c_simulator(tmp_path_factory) -> Path:
    if shutil.which("cc") is None or shutil.which("make") is None:
        pytest.skip("no C compiler (cc) or make found")
    out = tmp_path_factory.mktemp("heat1d_c") / "heat1d"
    subprocess.run(["make", "-s", "-C", str(ROOT / "examples" / "heat1d_c"), f"OUT={out}"], check=True,
                   capture_output=True)
    return out


def _steps(child, builtin, exact: bool):
    rng = np.random.default_rng(5)
    for B in (1, 9):
        x = 300 * rng.random((B, builtin.n_x))
        u = 20 * rng.random((B, builtin.n_u))
        w = rng.standard_normal((B, builtin.n_w))
        for given in (w, None):
            got = child.step(x, u, 3, given)
            with tridiag.use_kernel("lapack"):
                ref = builtin.step(x, u, 3, given)
            if exact:
                assert np.array_equal(got, ref)
            else:
                assert np.abs(got - ref).max() <= 1e-12 * np.abs(ref).max()
        # the disturbance moves the state: W really arrives (not read as zeros)
        assert not np.allclose(child.step(x, u, 3, w), child.step(x, u, 3, None))


@pytest.mark.parametrize("stream", ["0", "1"], ids=["whole-batch", "row-by-row"])
def test_a_v2_python_child_steps_with_w_as_the_builtin_bit_for_bit(stream, monkeypatch):
    monkeypatch.setenv("SOC_TEST_STREAM", stream)
    builtin = build_model({"name": "heat1d", "params": PARAMS})
    child = build_model({"command": PY, "params": {"model": "heat1d", **PARAMS}})
    assert child.n_w == builtin.n_w == 3
    _steps(child, builtin, exact=True)
    with pytest.raises(ModelError, match=r"step expects w \(B, 3\)"):
        child.step(np.zeros((2, 14)), np.zeros((2, 5)), 0, np.zeros((2, 2)))
    child.inner.close()


def test_the_c_example_with_disturbance_channels_steps_as_the_builtin(c_simulator):
    builtin = build_model({"name": "heat1d", "params": PARAMS})
    child = build_model({"command": [str(c_simulator)], "params": PARAMS})
    assert child.n_w == 3
    _steps(child, builtin, exact=False)
    plain = build_model({"command": [str(c_simulator)], "params": {"n": 14}})  # version 1: no n_w
    assert plain.n_w is None and not hasattr(plain.inner, "n_w")


def test_a_v1_child_has_no_n_w_and_is_refused_a_w():
    child = build_model({"command": PY, "params": {"model": "heat1d", "n": 12}})
    assert child.n_w is None and not hasattr(child.inner, "n_w")
    with pytest.raises(ModelError, match="declared no n_w"):
        child.inner.step(np.zeros((1, 12)), np.zeros((1, 5)), 0, np.zeros((1, 1)))
    child.inner.close()


CONFIG = {
    "model": {"name": "heat1d", "params": {"n": 14, "disturbance_channels": 2}},
    "horizon": {"steps": 16},
    "noise": {"process_cov": 4.0, "measurement_cov": 0.25, "initial_cov": 0.0},
    "cost": {"hold_start": 3.0},
    "optimize": {"max_iter": 4, "ensemble_size": 8},
    "identify": {"p": 4, "q": 4},
    "evaluate": {"runs": 40, "controllers": ["closed_loop", "open_loop", "oracle"], "figures": False},
}


def _run(tmp_path: Path, name: str, data: dict) -> dict:
    result = invoke("run", "--config", write_yaml(tmp_path / f"{name}.yaml", data), "--run-dir", tmp_path / name,
                    "--quiet")
    assert result.exit_code == 0, result.output
    run = tmp_path / name
    out = {f: load_artifact(run / f) for f in ("nominal.h5", "rom.h5", "gains.h5")}
    out["summary"] = json.loads((run / "summary.json").read_text())
    return out


def _compare(a: dict, b: dict, rtol: float) -> None:
    for f, names in (("nominal.h5", ("u",)), ("rom.h5", ("markov", "markov_w", "B_w")), ("gains.h5", ("K", "L"))):
        for name in names:
            mine, ref = np.asarray(a[f][name]), np.asarray(b[f][name])
            err = np.linalg.norm(mine - ref) / np.linalg.norm(ref)
            assert err <= rtol, (f, name, err)
    for name, entry in b["summary"]["controllers"].items():
        got = a["summary"]["controllers"][name]["expected_cost"]
        assert abs(got - entry["expected_cost"]) <= rtol * abs(entry["expected_cost"]), name


def test_a_pipeline_through_a_v2_python_child_equals_the_builtin_in_process_bit_for_bit(tmp_path):
    builtin = _run(tmp_path, "builtin", CONFIG)
    child = copy.deepcopy(CONFIG)
    child["model"] = {"command": PY, "params": {"model": "heat1d", **CONFIG["model"]["params"]}}
    _compare(_run(tmp_path, "child", child), builtin, 0.0)


def test_a_pipeline_through_the_v2_c_example_equals_the_builtin(c_simulator, tmp_path):
    builtin = _run(tmp_path, "builtin", CONFIG)
    child = copy.deepcopy(CONFIG)
    child["model"] = {"command": [str(c_simulator)], "params": CONFIG["model"]["params"]}
    _compare(_run(tmp_path, "c", child), builtin, 1e-8)


def test_a_bad_n_w_in_ready_is_one_line_exit_2(tmp_path, monkeypatch):
    monkeypatch.setenv("SOC_TEST_MISBEHAVE", json.dumps({"at": "hello", "how": "bad_n_w"}))
    data = copy.deepcopy(CONFIG)
    data["model"] = {"command": PY, "params": {"model": "linear", "n": 6}}
    result = invoke("optimize", "--config", write_yaml(tmp_path / "bad.yaml", data), "--run-dir", tmp_path / "r")
    assert result.exit_code == 2
    line = stderr_of(result).strip()
    assert "\n" not in line and "Traceback" not in line
    assert "model.command" in line and "READY" in line and "n_w must be a positive integer" in line and "got 0" in line
    assert not (tmp_path / "r" / "nominal.h5").exists()
