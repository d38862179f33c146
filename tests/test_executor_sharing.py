"""One executor per ``soc run``: the workers start once for all the stages; the oracle's
linearization is spread over them; a simulator run as a child process gets a child per worker.
Loopback only.
"""

from __future__ import annotations

import copy
import io
import json
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from soc_cli import executors, load_config
from soc_cli.progress import Progress
from soc_cli.stages import run_pipeline

from .clirun import invoke, stderr_of, write_yaml
from .test_executors import SMOKE, assert_same_bits, datasets, needs_dask, plugin_config, scheduler  # noqa: F401

ROOT = Path(__file__).resolve().parents[1]
SERVER = ROOT / "tests" / "plugins" / "proto_server.py"


class _CountingPool(executors.ProcessPoolExecutor):
    started: list[int] = []

    def __init__(self, *args, **kwargs):
        type(self).started.append(1)
        super().__init__(*args, **kwargs)


def test_soc_run_starts_the_pool_once_and_spreads_the_oracle(monkeypatch, tmp_path):
    """optimize, identify and evaluate each split their work (chunk 13) on one pool; the oracle's
    linearization steps 2 (n_x + n_u) = 50 rows per call through the spread model."""
    _CountingPool.started = []
    monkeypatch.setattr(executors, "ProcessPoolExecutor", _CountingPool)
    calls: list[tuple[int, int]] = []
    original = executors.SpreadModel.step

    def recording(self, x, u, k):
        calls.append((x.shape[0], k))
        return original(self, x, u, k)

    monkeypatch.setattr(executors.SpreadModel, "step", recording)
    config = write_yaml(tmp_path / "smoke.yaml", SMOKE)
    cfg = load_config(config).with_overrides({"executor.kind": "processes", "executor.chunk": 13,
                                              "evaluate.runs": 100})
    notes = io.StringIO()
    steps = run_pipeline(cfg, tmp_path / "procs", progress=Progress(stream=notes))
    assert [s.result is not None for s in steps] == [True] * 4
    assert len(_CountingPool.started) == 1
    # each stage says where its rollouts ran; design has none
    where = {line.split(":")[0]: line for line in notes.getvalue().splitlines() if ": executor processes: " in line}
    assert set(where) == {"optimize", "identify", "evaluate"}
    assert all(" went to 2 workers as " in line for line in where.values()), where
    n_x, n_u = SMOKE["model"]["params"]["n"], 5
    linearization = [k for rows, k in calls if rows == 2 * (n_x + n_u)]
    assert linearization == list(range(SMOKE["horizon"]["steps"]))


def _children() -> list[int]:
    """Process ids of the Python protocol server's running copies."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes()
        except OSError:
            continue
        if str(SERVER).encode() in cmdline:
            found.append(int(entry.name))
    return found


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="finds the children through /proc")
def test_a_subprocess_model_on_processes_gives_the_in_process_bits_and_leaves_no_child(tmp_path):
    """A simulator behind ``model.command`` (the Python protocol client serving the linear chain):
    each worker starts its own child; the artifacts equal the in-process run's, and when the run
    ends no child is left."""
    data = plugin_config("slow_chain")
    data["model"] = {"command": [sys.executable, str(SERVER)], "params": {"model": "linear", "n": 6}}
    data["evaluate"]["controllers"] = ["closed_loop", "open_loop", "oracle"]
    before = set(_children())
    local = write_yaml(tmp_path / "local.yaml", data)
    run_pipeline(load_config(local), tmp_path / "local")
    remote = copy.deepcopy(data)
    remote["executor"] = {"kind": "processes", "workers": 2, "chunk": 50}
    run_pipeline(load_config(write_yaml(tmp_path / "procs.yaml", remote)), tmp_path / "procs")
    assert_same_bits(tmp_path / "local", tmp_path / "procs")
    deadline = time.monotonic() + 10
    while set(_children()) - before and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not set(_children()) - before, "children of the workers are still running"


# -- a running cluster must run this process's versions ----------------------------------------


def _versions(**worker_packages) -> dict:
    mine = {"python": "3.11.7.final.0", "numpy": "2.4.6", "scipy": "1.17.1", "numba": "0.68.1",
            "soc_cli": "0.1.0", "cloudpickle": "3.1.3", "pandas": None}
    return {"client": {"packages": dict(mine)},
            "workers": {"tcp://10.0.0.2:4000": {"packages": dict(mine)},
                        "tcp://10.0.0.3:4000": {"packages": {**mine, **worker_packages}}}}


def test_version_mismatch_names_the_worker_and_the_package():
    assert executors.version_mismatch(_versions()) is None
    assert executors.version_mismatch(_versions(pandas="2.0")) is None     # not one that sets the bits
    assert executors.version_mismatch(_versions(numpy="1.26.4")) == (
        "worker tcp://10.0.0.3:4000 runs numpy 1.26.4, this process 2.4.6")
    assert executors.version_mismatch(_versions(soc_cli=None)) == (
        "worker tcp://10.0.0.3:4000 runs soc_cli (not installed), this process 0.1.0")


@needs_dask
def test_a_cluster_with_other_versions_is_refused_in_one_line(scheduler, monkeypatch, tmp_path):
    import distributed

    monkeypatch.setattr(distributed.Client, "get_versions",
                        lambda self, check=False, packages=None: _versions(scipy="1.10.0"))
    data = copy.deepcopy(SMOKE)
    data["executor"] = {"kind": "dask", "address": scheduler, "chunk": 13}
    config = write_yaml(tmp_path / "smoke.yaml", data)
    result = invoke("run", "--config", config, "--run-dir", tmp_path / "run", "--quiet")
    assert result.exit_code == 2, result.output
    assert stderr_of(result).strip().splitlines() == [
        "soc run: error: executor.address: worker tcp://10.0.0.3:4000 runs scipy 1.10.0, this process 1.17.1; "
        "the workers must run this process's versions (their results would not be a local run's bits): "
        "install the same environment on them"]
    assert not (tmp_path / "run").exists()         # made by this run, nothing in it: removed again


def test_mpc_and_replan_on_processes_give_the_in_process_bits(tmp_path):
    """The saturated smoke task with POD outputs, mpc and replan (innovation trigger): the Monte
    Carlo in chunks of 50 runs on a pool, each chunk's controller a copy (replan's with the
    worker's model). Every dataset and summary field identical, but the replans' model steps, a
    work counter (each chunk's replans run their own nominal)."""
    data = copy.deepcopy(SMOKE)
    data["identify"]["performance_outputs"] = {"kind": "pod", "modes": 6}
    data["evaluate"].update({"runs": 100, "controllers": ["closed_loop", "mpc", "replan"],
                             "replan": {"trigger": "innovation", "threshold": 0.05, "min_gap": 5}})
    config = write_yaml(tmp_path / "actuated.yaml", data)
    run_pipeline(load_config(config), tmp_path / "local")
    cfg = load_config(config).with_overrides({"executor.kind": "processes", "executor.chunk": 50})
    run_pipeline(cfg, tmp_path / "procs")
    local, procs = (json.loads((tmp_path / d / "summary.json").read_text()) for d in ("local", "procs"))
    assert local["saturate"] is True and local["controllers"]["replan"]["replans_mean"] > 0
    for summary in (local, procs):
        summary["controllers"]["replan"].pop("replan_model_steps")
        for metrics in summary["controllers"].values():
            for key in [k for k in metrics if "seconds" in k]:     # wall times
                metrics.pop(key)
    a, b = datasets(tmp_path / "local"), datasets(tmp_path / "procs")
    assert set(a) == set(b)
    for name in a:
        assert np.array_equal(a[name], b[name]), f"{name} differs from the in-process run"
    assert {k: v for k, v in local.items() if k not in ("timing_s", "model_time_s")} == {k: v for k, v in procs.items() if k not in ("timing_s", "model_time_s")}


def test_a_stage_says_when_its_rollouts_stayed_here():
    from soc_cli.models import build_model

    model = build_model({"name": "heat1d", "params": {"n": 10}})
    ex = executors.ProcessExecutor(model, workers=2)
    ex._timing = executors.StepTiming(call_s=0.0, row_s=1e-7)     # heat1d-fast: nothing repays a task
    assert ex.split(100, steps=10) == [(0, 100)]
    assert ex.describe() == ("executor processes: its batch of rollouts ran in this process (too little model "
                             "work to repay the workers' start or the shipping; executor.chunk: N forces tasks)")
    before = ex.counts()
    assert ex.describe(since=before) is None                     # nothing planned since
    forced = executors.ProcessExecutor(model, workers=2, chunk=30)
    assert len(forced.split(100, steps=10)) == 4 and forced.split(20) == [(0, 20)]
    assert forced.describe() == ("executor processes: 1 of 2 batches of rollouts went to 2 workers as 4 tasks; "
                                 "the other 1 ran in this process")
    before = forced.counts()
    forced.split(30)
    assert forced.describe(since=before) == ("executor processes: its batch of rollouts ran in this process "
                                             "(none is larger than one task, executor.chunk = 30 rollouts)")
    local = executors.Executor(model)
    local.split(100)
    assert local.describe() is None
    ex.close(), forced.close()
