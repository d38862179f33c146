"""Simulators as child processes (``model.command``): the protocol, the child's lifetime, the CLI.

The Python client (tests/plugins/proto_server.py, an independent reading of the spec) is tested
always; the C example (examples/heat1d_c) where a C compiler is found. Truth: the built-in
heat1d, which both clients serve — bitwise for the Python one (the same kernel), to rounding
for the C one — and the pipeline's artifacts made in-process.
"""

from __future__ import annotations

import copy
import gc
import hashlib
import json
import multiprocessing
import os
import pickle
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from soc_cli import build_model, load_artifact, load_config, run_pipeline
from soc_cli.config import config_from_dict
from soc_cli.errors import ConfigError, ModelError
from soc_cli.models import tridiag
from soc_cli.models.subprocess import SubprocessModel
from tests import clirun

try:
    import fcntl  # POSIX: the child's pipe sizes
except ImportError:  # pragma: no cover - Windows, where model.command does not run
    fcntl = None

ROOT = Path(__file__).resolve().parents[1]
SERVER = ROOT / "tests" / "plugins" / "proto_server.py"
PY = [sys.executable, str(SERVER)]


def served(params: dict, **spec) -> dict:
    """A model section running the Python client."""
    return {"command": PY, "params": params, **spec}


def gone(pid: int) -> bool:
    """The process no longer exists (reaped: a zombie still answers kill(pid, 0))."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


@pytest.fixture(autouse=True)
def clean_env(monkeypatch):
    for name in ("SOC_TEST_MISBEHAVE", "SOC_TEST_STREAM", "SOC_TEST_PID_DIR"):
        monkeypatch.delenv(name, raising=False)


def pipe_bytes(model: SubprocessModel) -> int:
    """The larger buffer of the running child's stdin and stdout pipes, asked of the pipes
    (F_GETPIPE_SZ, Linux); without that, the larger of 1 MiB (what soc asks for) and
    /proc/sys/fs/pipe-max-size (too much only makes a test's batch larger)."""
    child = model._child
    if hasattr(fcntl, "F_GETPIPE_SZ"):
        try:
            return max(fcntl.fcntl(s.fileno(), fcntl.F_GETPIPE_SZ) for s in (child.proc.stdin, child.proc.stdout))
        except OSError:
            pass
    try:
        return max(1 << 20, int(Path("/proc/sys/fs/pipe-max-size").read_text()))
    except (OSError, ValueError):
        return 1 << 20


# --- the Python client against the built-in -------------------------------------------------


def test_python_client_serves_the_builtin_bit_for_bit(monkeypatch):
    monkeypatch.setenv("SOC_KERNEL", "lapack")  # the child's kernel: no numba to import there
    builtin = build_model({"name": "heat1d", "params": {"n": 12}})
    child = build_model(served({"model": "heat1d", "n": 12}))
    assert (child.n_x, child.n_u, child.n_y, child.dt) == (builtin.n_x, builtin.n_u, builtin.n_y, builtin.dt)
    assert np.array_equal(child.initial_state(), builtin.initial_state())
    assert np.array_equal(child.coords, builtin.coords) and child.coords_unit == "m"
    assert (child.state_name, child.state_unit, child.input_name) == ("temperature", "°F", "heater input")
    assert child.input_names == builtin.input_names and child.output_names == builtin.output_names
    assert np.array_equal(child.u_lower, builtin.u_lower) and np.array_equal(child.u_upper, builtin.u_upper)
    assert child.default_cost() == builtin.default_cost()
    rng = np.random.default_rng(3)
    for B in (1, 7):
        x = 300 * rng.random((B, 12))
        u = 5 * rng.random((B, 5))
        with tridiag.use_kernel("lapack"):
            assert np.array_equal(child.step(x, u, 4), builtin.step(x, u, 4))
        assert np.array_equal(child.observe(x), builtin.observe(x))
    assert child.step(np.empty((0, 12)), np.empty((0, 5)), 0).shape == (0, 12)
    assert child.observe(np.empty((0, 12))).shape == (0, 5)
    child.inner.close()


@pytest.mark.parametrize("env", [{"SOC_TEST_STREAM": "1"},
                                 {"SOC_TEST_MISBEHAVE": json.dumps({"at": "step", "how": "stderr_flood"})}],
                         ids=["child-answers-row-by-row", "child-floods-stderr"])
def test_large_batches_cannot_deadlock(env, monkeypatch):
    """A request of three times the child's pipe buffer each way: soc reads the reply while it
    writes the request, and drains the child's stderr meanwhile.

    A client that wrote all of the request before reading would hang on the child that answers
    row by row once the request exceeds what both pipes hold (the child blocks writing its full
    stdout, then soc writing its full stdin): about twice the pipe size, which soc raises to
    1 MiB where it can, so the batch is sized from the pipes themselves (:func:`pipe_bytes`)."""
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    child = build_model(served({"model": "linear", "n": 100}, timeout_s=20.0))
    builtin = build_model({"factory": "tests.plugins.linear:make_model", "params": {"n": 100}})
    B = -(-3 * pipe_bytes(child.inner) // (8 * (100 + 2)))  # a STEP request: 8 (n_x + n_u) bytes a row
    x = np.random.default_rng(0).random((B, 100))
    u = np.ones((B, 2))
    reference = builtin.step(x, u, 0)  # to rounding: the child's BLAS steps it row by row
    assert np.abs(child.step(x, u, 0) - reference).max() <= 1e-13 * np.abs(reference).max()
    child.inner.close()


def test_observe_errors_name_the_time_the_framework_was_told(monkeypatch):
    """The child is not told k: CheckedModel names the time of the state observe() is given,
    the one stepped_to() set when the steps ran elsewhere (SpreadModel, on an executor's workers)."""
    monkeypatch.setenv("SOC_TEST_MISBEHAVE", json.dumps(misbehave("observe", "exit3")))
    model = build_model(served({"model": "linear", "n": 3}))
    model.step(np.ones((2, 3)), np.zeros((2, 2)), 0)
    model.stepped_to(7)
    with pytest.raises(ModelError, match=r"exited with code 3 during observe\(x\): .*\(at k=7\)$"):
        model.observe(np.ones((2, 3)))


# --- the child's lifetime ----------------------------------------------------------------------


def test_close_and_garbage_collection_reap_the_child():
    model = SubprocessModel(PY, {"model": "linear", "n": 4})
    pid = model.pid
    assert not gone(pid)
    model.close()
    assert model.pid is None and gone(pid)
    x = model.step(np.ones((2, 4)), np.zeros((2, 2)), 0)  # a closed model starts a new child
    pid = model.pid
    assert x.shape == (2, 4) and pid is not None
    del model
    gc.collect()
    assert gone(pid)


def test_rebuilt_from_its_spec_or_unpickled_each_model_has_its_own_child(tmp_path):
    spec = served({"model": "linear", "n": 5})
    first = build_model(spec, base_dir=tmp_path)
    again = build_model(first.spec, base_dir=first.base_dir)
    copied = pickle.loads(pickle.dumps(first.inner))
    pids = {first.inner.pid, again.inner.pid, copied.pid}
    assert len(pids) == 3 and None not in pids
    x, u = np.ones((3, 5)), np.ones((3, 2))
    assert np.array_equal(first.step(x, u, 1), again.step(x, u, 1))
    assert np.array_equal(first.step(x, u, 1), copied.step(x, u, 1))
    for m in (first.inner, again.inner, copied):
        m.close()
    assert all(gone(p) for p in pids)


def _step_in_fork(model, queue):
    queue.put((model.pid, model.step(np.ones((2, 3)), np.zeros((2, 2)), 0)))


def test_a_forked_copy_starts_its_own_child_and_leaves_the_parents_alone():
    model = SubprocessModel(PY, {"model": "linear", "n": 3})
    parent_pid = model.pid
    context = multiprocessing.get_context("fork")
    queue = context.Queue()
    proc = context.Process(target=_step_in_fork, args=(model, queue))
    proc.start()
    fork_child_pid, x = queue.get(timeout=30)
    proc.join(30)
    assert proc.exitcode == 0
    assert fork_child_pid != parent_pid and x.shape == (2, 3)
    assert model.pid == parent_pid and not gone(parent_pid)  # untouched by the fork's exit
    assert np.array_equal(model.step(np.ones((2, 3)), np.zeros((2, 2)), 0), x)
    model.close()


# --- the command's program -----------------------------------------------------------------


def test_a_relative_program_is_resolved_beside_the_config_and_runs_there(tmp_path, monkeypatch):
    beside = tmp_path / "configs"
    beside.mkdir()
    script = beside / "sim.sh"
    script.write_text(f"#!/bin/sh\n[ -f here.txt ] || exit 7\nexec {sys.executable} {SERVER}\n")
    script.chmod(0o755)
    (beside / "here.txt").write_text("the child runs in the config's directory\n")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    model = build_model({"command": ["./sim.sh"], "params": {"model": "linear", "n": 3}}, base_dir=beside)
    assert model.n_x == 3
    model.inner.close()


@pytest.mark.parametrize("command, fragments", [
    (["./no_such_sim"], ("model.command", "no_such_sim", "not found", "beside the config")),
    (["no_such_sim_on_path_0x1"], ("model.command", "not found on PATH")),
    (["./not_executable.sh"], ("model.command", "not executable", "chmod +x")),
    (["./sim/heat1d"], ("not found", "make -C", "make examples")),
])
def test_a_program_that_cannot_run_is_named(command, fragments, tmp_path):
    (tmp_path / "not_executable.sh").write_text("#!/bin/sh\n")
    (tmp_path / "sim").mkdir()
    (tmp_path / "sim" / "Makefile").write_text("all:\n")
    with pytest.raises(ModelError) as info:
        build_model({"command": command}, base_dir=tmp_path)
    message = str(info.value)
    assert "\n" not in message
    for fragment in fragments:
        assert fragment in message, message


def test_the_model_section_takes_exactly_one_source():
    cfg = config_from_dict({"model": {"command": ["./sim"], "params": {"n": 3}, "timeout_s": 5}})
    assert cfg.model.command == ["./sim"] and cfg.model.name is None and cfg.model.timeout_s == 5.0
    assert config_from_dict(yaml.safe_load(cfg.to_yaml())) == cfg
    assert "command" not in config_from_dict({}).model.model_dump()  # old sections hash as before
    for bad, fragment in [({"command": ["./sim"], "name": "heat1d"}, "not name and command"),
                          ({"command": ["./sim"], "factory": "a.b:c"}, "not factory and command"),
                          ({"timeout_s": 3}, "timeout_s"),
                          ({"command": []}, "model.command"),
                          ({"command": "./sim"}, "model.command"),
                          ({"command": ["./sim"], "timeout_s": -1}, "model.timeout_s")]:
        with pytest.raises(ConfigError, match="model") as info:
            config_from_dict({"model": bad})
        assert fragment in str(info.value), str(info.value)
    with pytest.raises(ModelError, match="not factory and command"):
        build_model({"command": ["./sim"], "factory": "a.b:c"})


# --- the pipeline through a child -------------------------------------------------------------


def _pipeline(tmp_path: Path, name: str, data: dict, base_dir: Path | None = None):
    path = (base_dir or tmp_path) / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    run = tmp_path / name
    run_pipeline(load_config(path), run)
    nominal, rom, gains = (load_artifact(run / f) for f in ("nominal.h5", "rom.h5", "gains.h5"))
    summary = json.loads((run / "summary.json").read_text())
    return nominal, rom, gains, summary


def _assert_same_results(a, b, rtol):
    """Nominal cost and control, Markov parameters, gains and expected costs agree to ``rtol``
    (relative, in the Frobenius norm; 0: bit for bit)."""
    (nom_a, rom_a, gains_a, sum_a), (nom_b, rom_b, gains_b, sum_b) = a, b
    assert abs(nom_a["cost"] - nom_b["cost"]) <= rtol * abs(nom_b["cost"])
    for art_a, art_b, name in [(nom_a, nom_b, "u"), (rom_a, rom_b, "markov"), (gains_a, gains_b, "L"),
                               (gains_a, gains_b, "K")]:
        mine, ref = np.asarray(art_a[name]), np.asarray(art_b[name])
        assert np.linalg.norm(mine - ref) <= rtol * np.linalg.norm(ref), (name, np.linalg.norm(mine - ref) / np.linalg.norm(ref))
    for name, entry in sum_b["controllers"].items():
        assert abs(sum_a["controllers"][name]["expected_cost"] - entry["expected_cost"]) <= rtol * entry["expected_cost"]


def test_pipeline_through_the_python_client_equals_the_model_in_process(tmp_path):
    """The linear chain served by the Python client against the same class as a factory: the
    same arithmetic in both processes, so the artifacts agree bit for bit."""
    in_process = copy.deepcopy(BASE)
    in_process["model"] = {"factory": "tests.plugins.linear:make_model", "params": {"n": 6}}
    in_process["evaluate"]["controllers"] = ["closed_loop", "open_loop", "oracle"]
    child = copy.deepcopy(in_process)
    child["model"] = served({"model": "linear", "n": 6})
    _assert_same_results(_pipeline(tmp_path, "child", child), _pipeline(tmp_path, "in_process", in_process), 0.0)


@pytest.fixture(scope="module")
def c_simulator(tmp_path_factory) -> Path:
    """examples/heat1d_c built into a temporary directory (skipped without cc and make)."""
    if shutil.which("cc") is None or shutil.which("make") is None:
        pytest.skip("no C compiler (cc) or make found")
    out = tmp_path_factory.mktemp("heat1d_c") / "heat1d"
    subprocess.run(["make", "-s", "-C", str(ROOT / "examples" / "heat1d_c"), f"OUT={out}"], check=True,
                   capture_output=True)
    return out


@pytest.mark.parametrize("params", [{"n": 20}, {}, {"n": 50, "dt": 20.0, "K_T": 3.0, "heater_nodes": [3, 17, 40],
                                                     "sensor_nodes": [0, 25, 49, 10]}])
def test_c_simulator_steps_as_the_builtin(c_simulator, params):
    child = build_model({"command": [str(c_simulator)], "params": params})
    builtin = build_model({"name": "heat1d", "params": params})
    assert np.array_equal(child.initial_state(), builtin.initial_state())
    assert np.array_equal(child.coords, builtin.coords)
    assert child.input_names == builtin.input_names and child.output_names == builtin.output_names
    assert child.default_cost() == builtin.default_cost() and child.state_unit == builtin.state_unit
    rng = np.random.default_rng(0)
    x = 300 * rng.random((64, builtin.n_x))  # 0..300 F: K on its floor next to hot nodes
    u = 20 * rng.random((64, builtin.n_u))
    stepped = child.step(x, u, 0)
    for kernel in tridiag.available():
        with tridiag.use_kernel(kernel):
            reference = builtin.step(x, u, 0)
        assert np.abs(stepped - reference).max() <= 1e-12 * np.abs(reference).max(), kernel
    assert np.array_equal(child.observe(x), builtin.observe(x))


def test_c_simulator_refuses_a_parameter_it_does_not_know(c_simulator):
    with pytest.raises(ModelError, match=r"reported an error during the handshake.*'colour'"):
        build_model({"command": [str(c_simulator)], "params": {"colour": 3}})


def test_example_subprocess_config_gives_the_builtin_smoke_results(c_simulator, tmp_path):
    """configs/example_subprocess.yaml (with the binary built here) against heat1d_smoke.yaml.

    The steps agree to rounding (above; bit for bit with numpy 2.4); the pipelines to ~1e-9 in
    the gains, not bitwise: the built-in's observe() returns a Fortran-ordered array
    (``x[:, nodes]``), the child's a C-ordered one, BLAS rounds the two by an ulp differently
    downstream, and the ROM's gains at the ill-conditioned end of the horizon amplify that."""
    example = yaml.safe_load((ROOT / "configs" / "example_subprocess.yaml").read_text())
    smoke = yaml.safe_load((ROOT / "configs" / "heat1d_smoke.yaml").read_text())
    assert {k: v for k, v in example.items() if k != "model"} == {k: v for k, v in smoke.items() if k != "model"}
    assert example["model"]["params"] == smoke["model"]["params"]
    for data in (example, smoke):
        data["evaluate"]["figures"] = False
        data["evaluate"]["runs"] = 100
    configs = tmp_path / "configs"  # the relative command resolves against the config's directory
    (configs / "sim").mkdir(parents=True)
    shutil.copy(c_simulator, configs / "sim" / "heat1d")
    example["model"]["command"] = ["./sim/heat1d"]
    _assert_same_results(_pipeline(tmp_path, "example", example, configs), _pipeline(tmp_path, "smoke", smoke), 1e-8)


# --- misbehaving children through the command line --------------------------------------------

BASE = {
    "model": served({"model": "linear", "n": 6}, timeout_s=1.5),
    "horizon": {"steps": 12},
    "noise": {"process_cov": 0.01, "measurement_cov": 0.01, "initial_cov": 0.0},
    "optimize": {"method": "lbfgsb", "max_iter": 2, "ensemble_size": 6},
    "identify": {"p": 3, "q": 3},
    "evaluate": {"runs": 20, "controllers": ["closed_loop", "open_loop"], "figures": False},
}


def invoke(args):
    return clirun.invoke(*args)


def snapshot(directory: Path) -> dict:
    return {str(p.relative_to(directory)): (hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns)
            for p in sorted(directory.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def child_run(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("child_run")
    (root / "cfg.yaml").write_text(yaml.safe_dump(BASE, sort_keys=False))
    result = invoke(["run", "--config", root / "cfg.yaml", "--run-dir", root / "run", "--quiet"])
    assert result.exit_code == 0, result.output
    return root


def misbehave(at: str, how: str, k: int | None = None, after: int = 0) -> dict:
    return {"at": at, "how": how, "k": k, "after": after}


CHILD_CASES = [
    # id, command, misbehaviour, fragments on stderr, config edit
    ("crash-exit-3", "optimize", misbehave("step", "exit3", k=3),
     ("model.command", "exited with code 3 during step(k=3)", "solver blew up"), None),
    ("crash-segv", "identify", misbehave("step", "segv", k=5), ("killed by signal 11", "SIGSEGV", "step(k=5)"), None),
    ("exit-0-mid-stage", "evaluate", misbehave("step", "exit0", after=8), ("exited with code 0 during step(k=",), None),
    ("hangs-past-timeout", "optimize", misbehave("step", "hang", k=2),  # optimize: a new timeout needs no fresh upstream
     ("did not answer step(k=2) within model.timeout_s = 1 s", "thinking hard"),
     lambda d: d["model"].update(timeout_s=1.0)),
    ("writes-garbage", "evaluate", misbehave("step", "garbage"), ("not a protocol frame", "stdout", "Hello from"), None),
    ("too-few-rows", "identify", misbehave("step", "rows", k=4), ("answered step(k=4) with", "rows"), None),
    ("error-frame", "optimize", misbehave("step", "error", k=1), ("reported an error during step(k=1)", "negative density"),
     None),
    ("nan-at-k", "optimize", misbehave("step", "nan", k=6), ("non-finite", "k=6"), None),
    # identify observes the nominal's x0, then each state after a step: the third observe is at k=2
    ("observe-crash", "identify", misbehave("observe", "exit3", after=2),
     ("exited with code 3 during observe(x)", "(at k=2)"), None),
    ("observe-nan", "identify", misbehave("observe", "nan", after=2), ("observe(x) returned non-finite values at k=2",),
     None),
    ("closes-stdout", "optimize", misbehave("step", "close_stdout", k=0), ("closed its stdout during step(k=0)",), None),
    ("handshake-crash", "design", misbehave("hello", "exit3"), ("exited with code 3 during the handshake",), None),
    ("handshake-hangs", "evaluate", misbehave("hello", "hang"), ("did not answer the handshake",),  # before freshness
     lambda d: d["model"].update(timeout_s=0.5)),
    ("handshake-lacks-n-y", "optimize", misbehave("hello", "missing_key"), ("handshake (READY) lacks n_y",), None),
    ("handshake-unknown-key", "optimize", misbehave("hello", "unknown_key"),
     ("handshake (READY) has unknown keys colour", "known: n_x, n_u, n_y, dt, coords_dim"), None),
    ("handshake-bad-count", "optimize", misbehave("hello", "bad_count"),  # linear n=6, no coords: 6 float64, sent 7
     ("handshake (READY) is followed by 7 float64, expected n_x (1 + coords_dim) = 6",), None),
    ("handshake-zero-n-y", "optimize", misbehave("hello", "zero_n_y"),
     ("proto_server.py: attribute n_y must be a positive integer, got 0",), None),
    ("handshake-error", "run", misbehave("hello", "error"), ("reported an error during the handshake",
                                                             "licence server unreachable"), None),
    ("program-not-found", "optimize", None, ("model.command", "not found", "nope_sim"),
     lambda d: d["model"].update(command=["./nope_sim"])),
    ("unknown-param", "optimize", None, ("reported an error during the handshake", "colour"),
     lambda d: d["model"]["params"].update(colour="red")),
]


@pytest.mark.parametrize("case", CHILD_CASES, ids=[c[0] for c in CHILD_CASES])
def test_a_misbehaving_child_is_one_line_exit_2_nothing_touched_and_reaped(case, child_run, tmp_path, monkeypatch):
    _, command, bad, fragments, edit = case
    run = tmp_path / "run"
    shutil.copytree(child_run / "run", run)
    data = copy.deepcopy(BASE)
    if edit is not None:
        edit(data)
    (tmp_path / "cfg.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    pids = tmp_path / "pids"
    pids.mkdir()
    monkeypatch.setenv("SOC_TEST_PID_DIR", str(pids))
    if bad is not None:
        monkeypatch.setenv("SOC_TEST_MISBEHAVE", json.dumps(bad))
    before = snapshot(run)
    result = invoke([command, "--config", tmp_path / "cfg.yaml", "--run-dir", run, "--quiet"])
    err = result.stderr
    lines = [line for line in err.splitlines() if line.strip()]
    context = f"exit {result.exit_code}\n{result.output}"
    assert result.exit_code == 2, context
    assert len(lines) == 1 and "Traceback" not in result.output, context
    for fragment in fragments:
        assert fragment in err, f"{fragment!r} not on stderr\n{context}"
    assert snapshot(run) == before, "an artifact was touched"
    started = [int(p.name) for p in pids.iterdir()]
    gc.collect()
    assert all(gone(pid) for pid in started), f"children left: {[p for p in started if not gone(p)]}"


def test_ctrl_c_stops_soc_and_its_child(tmp_path):
    """SIGINT to soc (the terminal's Ctrl-C reaches soc only: the child has a session of its
    own) while the child hangs: exit 130, no artifact, the child killed and reaped."""
    data = copy.deepcopy(BASE)
    data["model"]["timeout_s"] = 60.0
    (tmp_path / "cfg.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    pids = tmp_path / "pids"
    pids.mkdir()
    env = {**os.environ, "SOC_TEST_PID_DIR": str(pids), "SOC_TEST_MISBEHAVE": json.dumps(misbehave("step", "hang", k=2))}
    soc = subprocess.Popen([sys.executable, "-m", "soc_cli", "optimize", "--config", tmp_path / "cfg.yaml",
                            "--run-dir", tmp_path / "run", "--quiet"], env=env, cwd=ROOT,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=clirun.interruptible)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not any(pids.iterdir()):
            time.sleep(0.05)
        child = int(next(pids.iterdir()).name)
        time.sleep(0.5)  # into the hanging step
        soc.send_signal(signal.SIGINT)
        _, err = soc.communicate(timeout=20)
    finally:
        if soc.poll() is None:
            soc.kill()
            soc.wait()
    assert soc.returncode == 130, err
    assert "interrupted" in err
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and not gone(child):
        time.sleep(0.05)
    assert gone(child)
    assert not (tmp_path / "run" / "nominal.h5").exists()
