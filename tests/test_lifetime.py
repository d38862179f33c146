"""Nothing soc starts outlives it (soc_cli/lifetime.py), with real processes through ``python -m
soc_cli``: SIGTERM and SIGHUP stop soc like Ctrl-C (exit 143 / 129, the same cleanup); after a
SIGKILL of soc mid-stage, its process pool (forkserver, resource tracker, workers) and a command
model's child (and what that child started) are gone within seconds; the scratch directories a
killed soc left are removed by the next run, and never one whose owner still runs.

A process belongs to soc's tree when its environment carries ``SOC_PARENT_PID=<soc's pid>``
(soc's command line sets it for everything it starts; read from /proc).
"""

from __future__ import annotations

import copy
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from soc_cli.rundir import MANIFEST, PUBLISH_LOCK

from soc_cli import lifetime
from tests.clirun import invoke, write_yaml

ROOT = Path(__file__).resolve().parents[1]
SERVER = ROOT / "tests" / "plugins" / "proto_server.py"

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc, uses prctl")

SLOW = {   # a pool of 2 workers busy for seconds in the Monte Carlo (0.3 s per task of 50 runs)
    "model": {"factory": "tests.plugins.executor_models:slow", "params": {"n": 6, "row_seconds": 0.0005}},
    "horizon": {"steps": 12},
    "noise": {"process_cov": 0.01, "measurement_cov": 0.01, "initial_cov": 0.0},
    "optimize": {"max_iter": 2, "ensemble_size": 8},
    "identify": {"p": 3, "q": 3},
    "evaluate": {"runs": 2000, "figures": False},
}
COMMAND = {  # a command model (the Python client of the protocol) under a shell that forks it
    "model": {"command": ["sh", "-c", f"'{sys.executable}' '{SERVER}'; exit $?"],
              "params": {"model": "linear", "n": 6}, "timeout_s": 60.0},
    "horizon": {"steps": 12},
    "noise": {"process_cov": 0.01, "measurement_cov": 0.01, "initial_cov": 0.0},
    "optimize": {"method": "lbfgsb", "max_iter": 2, "ensemble_size": 6},
    "identify": {"p": 3, "q": 3},
    "evaluate": {"runs": 20, "figures": False},
}
HANG = json.dumps({"at": "step", "how": "hang", "k": 2})


def tree(soc: int) -> list[tuple[int, str]]:
    """The live processes (not zombies) whose environment names ``soc`` as their soc."""
    mark = f"{lifetime.MARKER}={soc}".encode() + b"\0"
    out = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            environ = Path(f"/proc/{entry}/environ").read_bytes()
            state = Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()[0]
            cmdline = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if (environ.startswith(mark) or b"\0" + mark in environ) and state != "Z":
            out.append((int(entry), cmdline[:100]))
    return out


def wait_for(predicate, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


def scratch(tmpdir: Path) -> list[str]:
    """soc's directories in the temporary directory the soc under test was given."""
    return sorted(p.name for p in tmpdir.iterdir() if p.name.startswith("soc-"))


def soc(args: list, tmp_path: Path, group: bool = False, **env: str) -> subprocess.Popen:
    """``python -m soc_cli ARGS`` with its own temporary directory (``tmp_path/tmp``)."""
    environ = {k: v for k, v in os.environ.items() if k != lifetime.MARKER}
    (tmp_path / "tmp").mkdir(exist_ok=True)
    environ.update(TMPDIR=str(tmp_path / "tmp"), **env)
    return subprocess.Popen([sys.executable, "-m", "soc_cli", *map(str, args)], cwd=ROOT, env=environ,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=group)


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()
        proc.communicate()


@pytest.fixture
def pool_run(tmp_path):
    """The slow pipeline's first three stages done in this process; the config then asks for a
    pool (not hashed: they stay fresh). ``(config, run_dir)``."""
    config = write_yaml(tmp_path / "slow.yaml", SLOW)
    run = tmp_path / "run"
    for stage in ("optimize", "identify", "design"):
        assert invoke(stage, "--config", config, "--run-dir", run, "--quiet").exit_code == 0
    write_yaml(config, {**SLOW, "executor": {"kind": "processes", "workers": 2, "chunk": 50}})
    return config, run


def start_busy_pool(config: Path, run: Path, tmp_path: Path, group: bool = False) -> subprocess.Popen:
    """``soc run`` with its pool's workers busy in the Monte Carlo (the first task is done)."""
    proc = soc(["run", "--config", config, "--run-dir", run], tmp_path, group=group)
    first = proc.stderr.readline()
    assert first.startswith("closed_loop: "), first + proc.stderr.read()
    members = tree(proc.pid)
    assert len(members) >= 4, members           # forkserver, resource tracker, 2 workers
    return proc


def start_hung_child(config: Path, tmp_path: Path, command: str = "optimize", children: int = 1,
                     hang: str = HANG, force: bool = False) -> tuple[subprocess.Popen, int]:
    """``soc COMMAND`` on the command model, its child hung in step(k=2) (``hang``) once
    ``children`` children were started (soc's, the pool workers'); ``(soc, the first child's pid)``."""
    pids = tmp_path / "pids"
    pids.mkdir()
    proc = soc([command, "--config", config, "--run-dir", tmp_path / "run", "--quiet", *(["--force"] if force else [])],
               tmp_path,
               SOC_TEST_PID_DIR=str(pids), SOC_TEST_MISBEHAVE=hang)
    started = lambda: len(list(pids.iterdir())) >= children   # noqa: E731
    assert wait_for(started, 60), proc.stderr.read() if proc.poll() is not None else ""
    time.sleep(0.5)                             # into the hanging step
    members = tree(proc.pid)
    assert len(members) >= 3, members           # the shell, the simulator it forked, soc's watchdog
    return proc, int(next(pids.iterdir()).name)


# -- SIGTERM and SIGHUP: like Ctrl-C ---------------------------------------------------------------


@pytest.mark.parametrize("signum, group", [(signal.SIGTERM, False), (signal.SIGHUP, True)],
                         ids=["sigterm-to-soc", "sighup-to-the-group"])
def test_a_signal_mid_stage_on_a_pool_is_an_interrupt(signum, group, pool_run, tmp_path):
    """SIGTERM to soc alone (``kill``, a service manager), SIGHUP to its whole process group (a
    terminal that closes): exit 128 + signal with one line, nothing published nor a temporary
    left in the run directory, no process of its tree left, its scratch directories removed."""
    config, run = pool_run
    proc = start_busy_pool(config, run, tmp_path, group=group)
    try:
        if group:
            os.killpg(proc.pid, signum)
        else:
            proc.send_signal(signum)
        _, err = proc.communicate(timeout=30)
    finally:
        stop(proc)
    name = signal.Signals(signum).name
    assert proc.returncode == 128 + signum, err
    assert err.strip().splitlines()[-1] == f"soc: stopped by {name}", err
    assert "Traceback" not in err, err
    # (manifest.json and .soc.publish: the run directory's record of what was published, unchanged)
    assert sorted(p.name for p in run.iterdir() if p.name not in (MANIFEST, PUBLISH_LOCK)) == \
        ["gains.h5", "nominal.h5", "rom.h5"]
    assert wait_for(lambda: not tree(proc.pid), 10), tree(proc.pid)
    assert scratch(tmp_path / "tmp") == []


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP], ids=["sigterm", "sighup"])
def test_a_signal_while_a_command_child_hangs_is_an_interrupt(signum, tmp_path):
    """The child hangs in a step: the signal stops soc (128 + signal, one line), which kills and
    reaps the child and what it started; nothing is written."""
    config = write_yaml(tmp_path / "cmd.yaml", COMMAND)
    proc, child = start_hung_child(config, tmp_path)
    try:
        proc.send_signal(signum)
        _, err = proc.communicate(timeout=20)
    finally:
        stop(proc)
    assert proc.returncode == 128 + signum, err
    assert err.strip().splitlines() == [f"soc: stopped by {signal.Signals(signum).name}"], err
    assert wait_for(lambda: not tree(proc.pid), 5), tree(proc.pid)
    assert not (tmp_path / "run" / "nominal.h5").exists()


def test_a_second_signal_does_not_cut_the_cleanup():
    """In-process: the first SIGTERM raises Terminated (a KeyboardInterrupt); a second one inside
    the same block is ignored; the handlers before are restored after."""
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(lifetime.Terminated) as caught:
        with lifetime.signals_as_interrupts():
            try:
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(1)                            # the handler runs before this ends
            finally:
                os.kill(os.getpid(), signal.SIGTERM)     # during the cleanup: ignored
                time.sleep(0.05)
    assert isinstance(caught.value, KeyboardInterrupt) and caught.value.signum == signal.SIGTERM
    assert lifetime.exit_code(caught.value) == 143
    assert signal.getsignal(signal.SIGTERM) is before


# -- SIGKILL: the children die with soc --------------------------------------------------------------


def test_sigkill_mid_stage_takes_the_pool_with_soc(pool_run, tmp_path):
    """SIGKILL of soc while its pool's workers are busy: within a few seconds no process of its
    tree is left (the kernel's PR_SET_PDEATHSIG down soc -> forkserver -> workers, then the
    resource tracker sees end-of-file); the scratch directories the killed soc could not
    remove are removed by the next run, which completes."""
    config, run = pool_run
    proc = start_busy_pool(config, run, tmp_path)
    proc.kill()
    proc.communicate(timeout=10)
    assert wait_for(lambda: not tree(proc.pid), 5), tree(proc.pid)
    left = scratch(tmp_path / "tmp")
    assert any(n.startswith("soc-executor-") for n in left), left    # what SIGKILL leaves
    again = soc(["evaluate", "--config", config, "--run-dir", run, "--runs", 200, "--quiet"], tmp_path)
    out, err = again.communicate(timeout=120)
    assert again.returncode == 0, err
    assert (run / "evaluation.h5").exists()
    assert scratch(tmp_path / "tmp") == []
    assert wait_for(lambda: not tree(again.pid), 5), tree(again.pid)


@pytest.mark.parametrize("where", ["soc", "pool"])
def test_sigkill_takes_a_hung_command_child_and_what_it_started(where, tmp_path):
    """SIGKILL of soc while its command model's child (a shell, and the simulator the shell
    forked, in a session of their own) hangs in a step, in soc itself (optimize) or on a pool
    worker (evaluate's Monte Carlo: the worker's own watchdog takes the worker's child): within
    a few seconds nothing of the tree is left."""
    data = copy.deepcopy(COMMAND)
    if where == "soc":
        proc, _ = start_hung_child(write_yaml(tmp_path / "cmd.yaml", data), tmp_path)
    else:
        # upstream made in this process on the same chain as a plugin (quick); evaluate --force
        config = write_yaml(tmp_path / "cmd.yaml", {**data, "model": {"factory": "tests.plugins.linear:make_model",
                                                                       "params": {"n": 6}}})
        for stage in ("optimize", "identify", "design"):
            assert invoke(stage, "--config", config, "--run-dir", tmp_path / "run", "--quiet").exit_code == 0
        data["executor"] = {"kind": "processes", "workers": 2, "chunk": 50}
        data["evaluate"]["runs"] = 100                                           # two tasks of 50
        write_yaml(config, data)
        # the Monte Carlo's tasks of 50 rows hang (soc's own child steps single rows)
        hang = json.dumps({"at": "step", "how": "hang", "k": 2, "min_rows": 50})
        proc, _ = start_hung_child(config, tmp_path, "evaluate", children=3, hang=hang, force=True)
        workers = [p for p, cmd in tree(proc.pid) if "forkserver" in cmd]
        assert len(workers) >= 3, tree(proc.pid)        # the forkserver and its two workers
    proc.kill()
    proc.communicate(timeout=10)
    assert wait_for(lambda: not tree(proc.pid), 5), tree(proc.pid)


# -- scratch directories ---------------------------------------------------------------------------


def test_a_scratch_directory_is_private_and_never_swept_while_its_owner_runs(tmp_path):
    """A PrivateDir is 0700; the sweep leaves a live owner's (another process holding its lock)
    alone, and removes it once that owner is killed."""
    code = ("import sys, time; from soc_cli.lifetime import PrivateDir; d = PrivateDir('soc-t-', sys.argv[1]); "
            "print(d.path, flush=True); time.sleep(60)")
    owner = subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        theirs = Path(owner.stdout.readline().strip())
        assert theirs.is_dir() and (theirs.stat().st_mode & 0o777) == 0o700
        (theirs / "data.pickle").write_bytes(b"x")
        mine = lifetime.PrivateDir("soc-t-", str(tmp_path))     # sweeps first: the owner runs
        assert theirs.is_dir() and (theirs / "data.pickle").exists()
        assert lifetime.sweep_stale("soc-t-", str(tmp_path)) == []
    finally:
        owner.kill()
        owner.wait()
    assert lifetime.sweep_stale("soc-t-", str(tmp_path)) == [str(theirs)]
    assert not theirs.exists() and Path(mine.path).is_dir()    # mine is held by this process
    mine.remove()
    assert not Path(mine.path).exists()
