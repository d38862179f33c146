"""Executors: the same artifacts, to the bit, whether the rollouts run here, on a process pool or
on a Dask cluster; a model's error from a worker reads as in-process; a lost worker's work is
redone; Ctrl-C stops the workers and writes nothing. Loopback only (a LocalCluster on 127.0.0.1).
"""

from __future__ import annotations

import ast
import copy
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import yaml

from soc_cli import load_config
from soc_cli.config import config_from_dict, section_hash
from soc_cli import executors
from soc_cli.errors import ConfigError, ModelError
from soc_cli.executors import (BANDWIDTH, TASK_SECONDS, Executor, ProcessExecutor, StepTiming, auto_chunk,
                               open_executor, time_step)
from soc_cli.facts import STAGES
from soc_cli.models import build_model
from soc_cli.numerics.simulation.montecarlo import merge_reports
from soc_cli.stages import run_pipeline
from soc_cli.stages.pipeline import freshness
from tests.clirun import interruptible, invoke, stderr_of, write_yaml

ROOT = Path(__file__).resolve().parents[1]
SMOKE = yaml.safe_load((ROOT / "configs" / "heat1d_smoke.yaml").read_text())
SMOKE["evaluate"]["figures"] = False
KINDS = ("nominal", "rom", "gains", "evaluation")

try:
    import distributed
except ImportError:     # the optional extra: the dask cases skip, the others run
    distributed = None
needs_dask = pytest.mark.skipif(distributed is None, reason="needs the optional extra soc_cli[dask]")


def plugin_config(factory: str, **params) -> dict:
    """A small pipeline on a plugin of tests/plugins/executor_models.py (a linear chain)."""
    return {
        "model": {"factory": f"tests.plugins.executor_models:{factory}", "params": {"n": 6, **params}},
        "horizon": {"steps": 12},
        "noise": {"process_cov": 0.01, "measurement_cov": 0.01, "initial_cov": 0.0},
        "optimize": {"max_iter": 2, "ensemble_size": 8},
        "identify": {"p": 3, "q": 3},
        "evaluate": {"runs": 200, "figures": False},
    }


def datasets(run_dir: Path) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for kind in KINDS:
        with h5py.File(run_dir / f"{kind}.h5", "r") as fh:
            fh.visititems(lambda name, item, kind=kind: out.__setitem__(f"{kind}:/{name}", item[()])
                          if isinstance(item, h5py.Dataset) else None)
            if kind in ("nominal", "evaluation"):   # the black-box work, wherever it ran (identify's
                out[f"{kind}:model_steps"] = np.asarray(fh.attrs["model_steps"])   # counts its chunks' nominals)
    return out


def summary(run_dir: Path) -> dict:
    data = json.loads((run_dir / "summary.json").read_text())
    data.pop("timing_s")
    data.pop("model_time_s")
    for metrics in data["controllers"].values():
        for key in [k for k in metrics if "seconds" in k]:
            metrics.pop(key)
    return data


def assert_same_bits(ref: Path, other: Path) -> None:
    a, b = datasets(ref), datasets(other)
    assert set(a) == set(b)
    for name in a:
        assert a[name].dtype == b[name].dtype and a[name].shape == b[name].shape, name
        assert np.array_equal(a[name], b[name]), f"{name} differs from the in-process run"
    assert summary(ref) == summary(other)


@pytest.fixture(scope="module")
def scheduler():
    if distributed is None:
        pytest.skip("needs the optional extra soc_cli[dask]")
    """A Dask scheduler with two single-threaded worker processes on 127.0.0.1 (its address)."""
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                       dashboard_address=None, silence_logs=logging.CRITICAL,
                                       scheduler_kwargs={"dashboard_address": "127.0.0.1:0"})
    yield cluster.scheduler_address
    cluster.close()


@pytest.fixture(scope="module")
def smoke(tmp_path_factory) -> tuple[Path, Path]:
    """configs/heat1d_smoke.yaml (no figures) and its pipeline run in this process."""
    root = tmp_path_factory.mktemp("smoke")
    config = write_yaml(root / "smoke.yaml", SMOKE)
    run_pipeline(load_config(config), root / "local")
    return config, root / "local"


# -- the config section ------------------------------------------------------------------------


@pytest.mark.parametrize("section, message", [
    ({"kind": "dsk"}, "executor.kind: unknown executor 'dsk' (did you mean 'dask'?)"),
    ({"workers": 2}, "executor.workers: only for kind processes or dask"),
    ({"chunk": 100}, "executor.chunk: only for kind processes or dask"),
    ({"kind": "processes", "address": "tcp://127.0.0.1:8786"}, "executor.address: only for kind dask"),
    ({"kind": "dask", "address": "tcp://127.0.0.1:8786", "workers": 2}, "executor.workers: the cluster behind"),
    ({"kind": "processes", "chunk": 0}, "executor.chunk: input should be greater than 0"),
    ({"kind": "processes", "chunk": "some"}, "executor.chunk: must be a positive integer or 'auto'"),
    ({"kind": "processes", "workers": True}, "executor.workers:"),
])
def test_bad_executor_sections_name_the_key(section, message):
    with pytest.raises(ConfigError) as err:
        config_from_dict({"executor": section})
    assert message in str(err.value)


def test_spelled_out_defaults_are_accepted():
    cfg = config_from_dict({"executor": {"kind": "local", "workers": None, "address": None, "chunk": "auto"}})
    assert cfg.executor.kind == "local"
    assert config_from_dict(cfg.resolved()) == cfg   # an artifact's config_yaml loads again


def test_dask_without_the_extra_is_one_line(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)     # `import distributed` fails
    config = write_yaml(tmp_path / "c.yaml", {**SMOKE, "executor": {"kind": "dask"}})
    result = invoke("optimize", "--config", config, "--run-dir", tmp_path / "run")
    assert result.exit_code == 2
    assert stderr_of(result).strip().splitlines() == [
        "soc optimize: error: executor.kind: dask needs the optional extra: pip install 'soc_cli[dask]'"]
    assert not (tmp_path / "run").exists()


def test_no_stage_hashes_the_executor():
    base = config_from_dict(SMOKE)
    for section in ({"kind": "processes", "workers": 3, "chunk": 7}, {"kind": "dask", "address": "tcp://h:1"}):
        other = config_from_dict({**SMOKE, "executor": section})
        for stage in STAGES:
            assert "executor" not in stage.sections
            assert section_hash(other, stage.name) == section_hash(base, stage.name)


def test_changing_the_executor_leaves_every_artifact_fresh(smoke, tmp_path):
    config, local = smoke
    run = tmp_path / "run"
    shutil.copytree(local, run)
    other = write_yaml(tmp_path / "procs.yaml", {**SMOKE, "executor": {"kind": "processes", "chunk": 50}})
    cfg = load_config(other)
    assert all(freshness(cfg, run, s.name) == (True, "") for s in STAGES)
    result = invoke("run", "--config", other, "--run-dir", run, "--quiet")
    assert result.exit_code == 0, result.output
    assert result.output.splitlines() == [f"{s.name}: fresh, skipped" for s in STAGES]


# -- the same bits -----------------------------------------------------------------------------


def test_processes_give_the_in_process_bits(smoke, tmp_path):
    """optimize's step calls split by rows (chunk 13: the EnKF's 17 rows and the 26 perturbed
    rollouts in two tasks each), the Monte Carlo in chunks of 50 runs: every dataset and summary
    field identical."""
    config, local = smoke
    cfg = load_config(config).with_overrides({"executor.kind": "processes", "executor.chunk": 13})
    run_pipeline(cfg, tmp_path / "procs")
    assert_same_bits(local, tmp_path / "procs")


def test_dask_gives_the_in_process_bits(smoke, scheduler, tmp_path):
    """On a running scheduler: the 26 perturbed rollouts in two tasks per step (the EnKF's 17
    rows stay here), the runs in chunks of 50."""
    config, local = smoke
    cfg = load_config(config).with_overrides(
        {"executor.kind": "dask", "executor.address": scheduler, "executor.chunk": 20})
    run_pipeline(cfg, tmp_path / "dask")
    assert_same_bits(local, tmp_path / "dask")


# -- faults ------------------------------------------------------------------------------------


def test_a_model_error_in_a_worker_reads_as_in_process(tmp_path):
    """The plugin raises at k = 3 in the Monte Carlo: the same one line, exit 2, nothing written;
    on a pool and on a LocalCluster the executor starts itself."""
    lines = {}
    for kind in ("local", "processes", "dask")[: 3 if distributed is not None else 2]:
        data = plugin_config("raises_in_monte_carlo")
        if kind != "local":
            data["executor"] = {"kind": kind, "chunk": 50}
        config = write_yaml(tmp_path / f"{kind}.yaml", data)
        result = invoke("run", "--config", config, "--run-dir", tmp_path / kind, "--quiet")
        assert result.exit_code == 2, result.output
        lines[kind] = stderr_of(result).strip().splitlines()
        assert not (tmp_path / kind / "evaluation.h5").exists()
        assert not list((tmp_path / kind).glob(".*tmp*"))
    assert lines["local"] == [
        "soc run: error: model tests.plugins.executor_models:raises_in_monte_carlo: step(x, u, k=3) raised "
        "RuntimeError: the solver diverged at step 3"]
    assert all(line == lines["local"] for line in lines.values()), lines


@pytest.mark.parametrize("kind", ["processes", pytest.param("dask", marks=needs_dask)])
def test_a_killed_worker_mid_stage_still_completes(kind, request, tmp_path):
    """The first Monte Carlo chunk kills its worker process (os._exit); the pool is rebuilt, or
    Dask reschedules the task, and the artifacts are those of the in-process run."""
    marker = tmp_path / "killed"
    data = plugin_config("kills_worker_once", marker=str(marker))
    local = write_yaml(tmp_path / "local.yaml", data)
    assert invoke("run", "--config", local, "--run-dir", tmp_path / "local", "--quiet").exit_code == 0
    assert not marker.exists()                                # the main process never dies
    data["executor"] = {"kind": kind, "chunk": 50}
    if kind == "dask":
        data["executor"]["address"] = request.getfixturevalue("scheduler")
    remote = write_yaml(tmp_path / f"{kind}.yaml", data)
    result = invoke("run", "--config", remote, "--run-dir", tmp_path / kind, "--quiet")
    assert result.exit_code == 0, result.output
    assert marker.exists()                                    # a worker did die
    assert_same_bits(tmp_path / "local", tmp_path / kind)


def test_a_pool_that_keeps_dying_gives_up_with_one_line(monkeypatch):
    monkeypatch.setattr(executors, "MAX_RESTARTS", 1)
    model = build_model({"factory": "tests.plugins.executor_models:kills_worker", "params": {"n": 4, "min_rows": 1}})
    with ProcessExecutor(model, workers=1, chunk=1) as ex:
        tasks = [(np.ones((1, 4)), np.zeros((1, 2)), 0)] * 2
        with pytest.raises(ModelError) as err:
            list(ex.map(executors.step_rows, tasks))
    assert str(err.value).startswith("executor processes: a worker process died 2 times while running tasks")


def _group_processes(pgid: int) -> list[int]:
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                if os.getpgid(int(entry)) == pgid and Path(f"/proc/{entry}/cmdline").read_bytes():
                    out.append(int(entry))
            except OSError:
                pass
    return out


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("kind", ["processes", pytest.param("dask", marks=needs_dask)])
def test_ctrl_c_stops_the_workers_and_writes_nothing(kind, tmp_path):
    """SIGINT to the whole process group (a terminal's Ctrl-C) mid-Monte Carlo, on a pool or a
    LocalCluster: exit 130 with one line (the workers print nothing), no evaluation.h5 (nor a
    temporary), and no process of the group left behind. The pool through ``soc run`` (its one
    executor for every stage; the first three are fresh), the LocalCluster through ``soc evaluate``
    (the stage's own)."""
    data = plugin_config("slow", row_seconds=0.0005)
    data["evaluate"]["runs"] = 2000
    config = write_yaml(tmp_path / "slow.yaml", data)
    run = tmp_path / "run"
    for stage in ("optimize", "identify", "design"):
        assert invoke(stage, "--config", config, "--run-dir", run, "--quiet").exit_code == 0
    data["executor"] = {"kind": kind, "chunk": 50}            # 0.3 s per task
    write_yaml(config, data)   # not hashed: the artifacts stay fresh
    command = "run" if kind == "processes" else "evaluate"
    proc = subprocess.Popen([sys.executable, "-m", "soc_cli", command, "--config", str(config), "--run-dir",
                             str(run)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=interruptible)
    try:
        first = proc.stderr.readline()            # the first chunk is done: the workers are busy
        assert first.startswith("closed_loop: "), first
        assert len(_group_processes(proc.pid)) >= 3
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, err
    assert err.strip().splitlines() == ["soc: interrupted"], err
    # (manifest.json and .soc.publish: the run directory's record of what was published, unchanged)
    assert sorted(p.name for p in run.iterdir() if p.name not in ("manifest.json", ".soc.publish")) == \
        ["gains.h5", "nominal.h5", "rom.h5"]
    deadline = time.time() + 10
    while _group_processes(proc.pid) and time.time() < deadline:
        time.sleep(0.1)
    assert _group_processes(proc.pid) == []


# -- planning ----------------------------------------------------------------------------------


def test_auto_chunk_rules():
    fast = StepTiming(call_s=5e-5, row_s=1e-7)          # heat1d-like: never worth shipping
    assert auto_chunk(fast, 200, 40, workers=2) == 200
    slow = StepTiming(call_s=0.0, row_s=0.01)           # 10 ms per row-step
    assert auto_chunk(slow, 17, 1, workers=2) == 9      # a step call of 17 rows: two tasks
    assert auto_chunk(slow, 25, 1, workers=2) == 13     # 13 + 12 rows (one wave), not 10 + 10 + 5
    assert auto_chunk(slow, 35, 1, workers=3) == 12     # 12 + 12 + 11, not 10 + 10 + 10 + 5
    assert auto_chunk(slow, 45, 1, workers=2) == 12     # 4 tasks, two full waves, not 10 x 4 + 5
    assert auto_chunk(slow, 5, 1, workers=2) == 5       # 50 ms in all: not worth a round trip
    assert auto_chunk(slow, 1000, 40, workers=2) == 125  # ~4 tasks per worker
    assert auto_chunk(slow, 1000, 40, workers=1) == 1000
    per_call = StepTiming(call_s=0.01, row_s=1e-5)      # a vectorized simulator: a task pays its calls
    assert auto_chunk(per_call, 10_000, 10, workers=2) == 5000
    # rows that cost more to ship than to compute stay here
    assert auto_chunk(StepTiming(0.0, 1e-3), 1000, 1, workers=2, item_bytes=int(1e-3 * BANDWIDTH)) == 1000
    assert TASK_SECONDS == 0.1


def test_auto_starts_the_workers_only_for_work_that_repays_their_start():
    """Plans run here until the time they would have saved passes the workers' start cost."""
    model = build_model({"name": "heat1d", "params": {"n": 10}})
    ex = ProcessExecutor(model, workers=2)
    ex._timing = StepTiming(call_s=0.0, row_s=0.01)        # a slow model: a call of 17 rows saves 85 ms
    plans = [ex.split(17, steps=1) for _ in range(20)]
    assert ex.startup_s == 1.5 and not ex._started()
    assert plans[:17] == [[(0, 17)]] * 17                  # 17 x 85 ms < 1.5 s
    assert plans[17:] == [[(0, 9), (9, 17)]] * 3
    assert ex.split(10_000, steps=30, multiple=50)[0] == (0, 1250)   # about 4 tasks per worker
    ex.close()


def test_split_keeps_whole_blocks():
    model = build_model({"name": "heat1d", "params": {"n": 10}})
    ex = ProcessExecutor(model, workers=2, chunk=60)
    assert ex.split(230, steps=16, multiple=50) == [(0, 100), (100, 200), (200, 230)]
    assert ex.split(7, steps=1) == [(0, 7)]
    assert Executor(model).split(230, steps=16, multiple=50) == [(0, 230)]
    ex.close()


def test_time_step_sees_the_cost_per_row():
    model = build_model({"factory": "tests.plugins.executor_models:slow",
                         "params": {"n": 4, "row_seconds": 0.002, "call_seconds": 0.004}})
    # wall-clock work: a busy machine can only stretch it (loose bounds, not a benchmark); a
    # machine busy enough to stretch one timing past them gets two more tries
    for _ in range(3):
        t = time_step(model, model.initial_state(), np.zeros(model.n_u))
        if 0.001 < t.row_s < 0.02 and 0.002 < t.call_s < 0.04:
            break
    assert 0.001 < t.row_s < 0.02 and 0.002 < t.call_s < 0.04, t


def test_saturation_keeps_every_run_independent_of_its_batch():
    """A run's applied deviation must not depend on whether another run of its batch hit a bound
    (the chunks of an executor are batches of another size); guards the Monte Carlo's clip."""
    from soc_cli.numerics.control.controllers import LQGController
    from soc_cli.numerics.cost import TaskCost
    from soc_cli.numerics.control.lqg import kalman_gains, lqr_gains
    from tests.numerics.runs import simulate_arrays as simulate
    from tests.plugins.executor_models import RowwiseChain

    m, N = RowwiseChain(n=4, n_u=2, n_y=2, decay=0.8, seed=3), 20
    u = np.full((N, m.n_u), 0.5)
    x = m.nominal(u)
    A, B, C = (np.repeat(M[None], n, 0) for M, n in ((m.A, N), (m.B, N), (m.C, N + 1)))
    L, _ = lqr_gains(A, B, np.repeat(np.eye(4)[None], N, 0), 0.01 * np.eye(2), np.eye(4))
    K, _ = kalman_gains(A, B, C, 0.05 * np.eye(2), 0.02 * np.eye(2), np.zeros((4, 4)))
    cost = TaskCost.build(target=x[-1], N=N, dt=m.dt, hold_start=0.0, transient_weight=1.0, hold_weight=1.0,
                          control_weight=0.1, covariance_weight=0.0, band=None, u_lower=None, u_upper=None)
    args = (m, LQGController(A, B, C, L, K), x, u, m.observe(x), cost, 300, 4, np.zeros(4),
            np.sqrt(0.05) * np.eye(2), np.sqrt(0.02) * np.eye(2))
    bounds = (np.full(2, 0.3), np.full(2, 0.7))          # a few runs hit them at some steps (~5 %)
    whole, blocks = simulate(*args, batch=300, bounds=bounds), simulate(*args, batch=50, bounds=bounds)
    assert 0.01 < whole.saturated_fraction < 0.2
    assert np.array_equal(whole.cost, blocks.cost) and np.array_equal(whole.error_std, blocks.error_std)


def test_merge_reports_adds_and_takes_the_maximum():
    assert merge_reports([{"solves": 3, "iterations_max": 4, "s": 0.5}, {"solves": 2, "iterations_max": 7, "s": 1.0}]) \
        == {"solves": 5, "iterations_max": 7, "s": 1.5}


def test_a_live_model_is_never_shipped():
    model = build_model({"name": "heat1d", "params": {"n": 10}})
    with open_executor(config_from_dict({"executor": {"kind": "processes"}}).executor, model) as ex:
        with pytest.raises(TypeError, match="never shipped"):
            copy.deepcopy(ex.spread())


def test_executors_import_no_stage_config_or_file_layer():
    tree = ast.parse((ROOT / "soc_cli" / "executors.py").read_text())
    imported = {name for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.level
                for name in ([node.module] if node.module else [a.name for a in node.names])}   # from . import x
    assert imported <= {"errors", "models", "lifetime"}, imported
    for path in (ROOT / "soc_cli" / "numerics").rglob("*.py"):   # they take an executor, never import one
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                names = [node.module or ""] if isinstance(node, ast.ImportFrom) else [a.name for a in node.names]
                assert not any("executors" in name for name in names), path.name


def test_performance_outputs_on_processes_give_the_in_process_bits(tmp_path):
    """identify.performance_outputs (POD, 4 modes): both passes of the impulse experiments on a
    process pool (chunk 13: tasks of 3 whole impulse times), each task's part of the sketch and
    of the projections merged in task order: every dataset and summary field identical."""
    data = copy.deepcopy(SMOKE)
    data["identify"]["performance_outputs"] = {"kind": "pod", "modes": 4}
    config = write_yaml(tmp_path / "pod.yaml", data)
    run_pipeline(load_config(config), tmp_path / "local")
    cfg = load_config(config).with_overrides({"executor.kind": "processes", "executor.chunk": 13})
    run_pipeline(cfg, tmp_path / "procs")
    assert_same_bits(tmp_path / "local", tmp_path / "procs")
