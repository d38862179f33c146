"""One writer per run directory, and an environment that fails is not a bug.

Real processes throughout: a second writer, a holder in another PID namespace (``unshare``),
a full disk (``RLIMIT_FSIZE``, and a small tmpfs where mounting is allowed), a read-only run
directory (a read-only bind mount: chmod does not stop root). Each environment case is one
line on stderr, exit 2, the previous set intact, no temporary left; where the environment
forbids the setup the test is skipped with the reason.
"""

from __future__ import annotations

import hashlib
import os
import resource
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from soc_cli.rundir import LOCK_NAME
from tests.clirun import copy_of, finished_run, invoke, stderr_of, write_yaml
from tests.tiny import tiny_config

ROOT = Path(__file__).resolve().parents[1]
TINY = tiny_config()


def _env() -> dict[str, str]:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    env.pop("SOC_TEST_KILL_AT", None)
    return env


SOC = [sys.executable, "-m", "soc_cli"]

# Holds the run directory's writer lock as soc does, says so, and sleeps until killed.
HOLDER = textwrap.dedent(
    """
    import sys, time
    from soc_cli.rundir import writer_lock
    with writer_lock(sys.argv[1]):
        print("locked", flush=True)
        time.sleep(float(sys.argv[2]))
    """
)


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> tuple[Path, Path]:
    return finished_run(tmp_path_factory.mktemp("rundir"), TINY)


@pytest.fixture
def run_copy(base, tmp_path) -> tuple[Path, Path]:
    return copy_of(base, tmp_path)


def snapshot(directory: Path) -> dict[str, str]:
    return {str(p.relative_to(directory)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(directory.rglob("*")) if p.is_file() and p.name != LOCK_NAME}


def _leftovers(run: Path) -> list[str]:
    return [str(p.relative_to(run)) for p in run.rglob("*") if ".tmp." in p.name]


def _one_line(proc_or_result) -> str:
    err = proc_or_result.stderr if isinstance(proc_or_result, subprocess.CompletedProcess) else stderr_of(proc_or_result)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def _start_holder(run: Path, prefix: list[str] | None = None, seconds: float = 60) -> subprocess.Popen:
    proc = subprocess.Popen([*(prefix or []), sys.executable, "-c", HOLDER, str(run), str(seconds)], cwd=ROOT,
                            env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    if line.strip() != "locked":
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f"the holder did not take the lock: {line!r} {err}")
    return proc


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()
    proc.communicate()


# --- one writer ------------------------------------------------------------------------------------


def test_a_second_writer_exits_at_once_naming_the_holder(run_copy):
    cfg, run = run_copy
    before = snapshot(run)
    holder = _start_holder(run)
    try:
        t0 = time.monotonic()
        second = subprocess.run([*SOC, "evaluate", "--config", cfg, "--run-dir", run, "--quiet"], cwd=ROOT,
                                env=_env(), capture_output=True, text=True, timeout=60)
        seconds = time.monotonic() - t0
    finally:
        _stop(holder)
    assert second.returncode == 2
    line = _one_line(second)
    assert f"in use by another soc: pid {holder.pid} on host {os.uname().nodename}" in line, line
    assert "since 20" in line and "--wait" in line and "(python " in line
    assert seconds < 15, seconds
    assert snapshot(run) == before and _leftovers(run) == []


def test_every_writing_command_is_refused_while_another_writes(run_copy):
    cfg, run = run_copy
    holder = _start_holder(run)
    try:
        for argv in (["optimize", "--config", cfg, "--run-dir", run, "--quiet"],
                     ["identify", "--config", cfg, "--run-dir", run, "--quiet"],
                     ["design", "--config", cfg, "--run-dir", run, "--quiet"],
                     ["run", "--config", cfg, "--run-dir", run, "--quiet", "--force"],
                     ["report", run]):
            result = invoke(*argv)
            assert result.exit_code == 2, (argv, result.output)
            assert "in use by another soc" in _one_line(result)
        # a reader is not a writer: inspect reads while the holder writes
        assert invoke("inspect", run / "nominal.h5").exit_code == 0
    finally:
        _stop(holder)


def test_wait_waits_for_the_holder_then_runs(run_copy):
    cfg, run = run_copy
    holder = _start_holder(run, seconds=6.0)
    try:
        t0 = time.monotonic()
        waited = subprocess.run([*SOC, "design", "--config", cfg, "--run-dir", run, "--wait"], cwd=ROOT, env=_env(),
                                capture_output=True, text=True, timeout=120)
        seconds = time.monotonic() - t0
    finally:
        _stop(holder)
    assert waited.returncode == 0, waited.stderr
    assert f"waiting for {run}: in use by pid {holder.pid} on host" in waited.stderr
    assert seconds >= 1.0
    assert not (run / LOCK_NAME).exists(), "the holder removes the lock file when it ends"


def test_the_lock_dies_with_its_holder(run_copy):
    cfg, run = run_copy
    holder = _start_holder(run)
    holder.send_signal(signal.SIGKILL)
    _stop(holder)
    assert (run / LOCK_NAME).exists(), "a killed holder leaves the file; the kernel released the lock"
    result = invoke("design", "--config", cfg, "--run-dir", run, "--quiet")
    assert result.exit_code == 0, result.output


def _unshare_pid() -> list[str]:
    try:
        probe = subprocess.run(["unshare", "-p", "-f", "--kill-child", sys.executable, "-c",
                                "import os; print(os.getpid())"], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired) as err:
        pytest.skip(f"unshare is not available here ({err})")
    if probe.returncode != 0 or probe.stdout.strip() != "1":
        pytest.skip(f"a new PID namespace is not allowed here: {probe.stderr.strip() or probe.stdout.strip()}")
    return ["unshare", "-p", "-f", "--kill-child"]


def test_the_lock_holds_across_pid_namespaces(run_copy):
    """Two containers sharing a volume both have pid 1: the lock is the kernel's, not a pid file."""
    prefix = _unshare_pid()
    cfg, run = run_copy
    before = snapshot(run)
    holder = _start_holder(run, prefix=prefix)
    try:
        # the holder is pid 1 in its namespace; a writer here (and one in yet another namespace) is refused
        here = invoke("evaluate", "--config", cfg, "--run-dir", run, "--quiet")
        there = subprocess.run([*prefix, *SOC, "evaluate", "--config", cfg, "--run-dir", run, "--quiet"], cwd=ROOT,
                               env=_env(), capture_output=True, text=True, timeout=120)
    finally:
        _stop(holder)
    assert here.exit_code == 2 and "in use by another soc: pid 1 on host" in _one_line(here)
    assert there.returncode == 2 and "in use by another soc: pid 1 on host" in _one_line(there)
    assert snapshot(run) == before and _leftovers(run) == []
    # a writer in another namespace, holder gone: runs, and its temporaries never collide with ours
    done = subprocess.run([*prefix, *SOC, "evaluate", "--config", cfg, "--run-dir", run, "--quiet", "--runs", "30"],
                          cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert _leftovers(run) == []


def test_two_evaluates_at_once_never_mix_their_sets(run_copy):
    """Two real writers started together: one publishes its whole set, the other is refused (or,
    with --wait, publishes its whole set after): evaluation.h5 and summary.json always agree."""
    import json

    from soc_cli.artifacts import read_artifact

    cfg, run = run_copy
    procs = [subprocess.Popen([*SOC, "evaluate", "--config", cfg, "--run-dir", run, "--quiet", "--runs", str(n),
                               *extra], cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for n, extra in ((60, ["--wait"]), (70, ["--wait"]))]
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    runs = read_artifact(run / "evaluation.h5", "evaluation").attrs["runs"]
    assert json.loads((run / "summary.json").read_text())["runs"] == runs and runs in (60, 70)
    assert _leftovers(run) == []


# --- the environment ---------------------------------------------------------------------------------


def _fsize_limited(limit: int):
    def setup() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)   # so a write past the limit raises EFBIG
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return setup


def test_a_full_disk_is_one_line_and_leaves_the_previous_set(run_copy):
    """RLIMIT_FSIZE in the child: every write past 8 KiB fails (EFBIG), as on a full disk."""
    cfg, run = run_copy
    before = snapshot(run)
    for argv in (["optimize", "--config", cfg, "--run-dir", run, "--quiet", "--seed", "5"],
                 ["evaluate", "--config", cfg, "--run-dir", run, "--quiet", "--runs", "30"]):
        proc = subprocess.run([*SOC, *map(str, argv)], cwd=ROOT, env=_env(), capture_output=True, text=True,
                              timeout=120, preexec_fn=_fsize_limited(8 << 10))
        assert proc.returncode == 2, proc.stderr
        line = _one_line(proc)
        assert "cannot be written" in line and "File too large (EFBIG)" in line and "nothing was replaced" in line
        assert snapshot(run) == before, argv
        assert _leftovers(run) == [], argv


def _in_mount_namespace(script: str) -> subprocess.CompletedProcess:
    return subprocess.run(["unshare", "-m", "sh", "-c", script], cwd=ROOT, env=_env(), capture_output=True,
                          text=True, timeout=180)


def _mounts_allowed(tmp_path: Path) -> None:
    probe = tmp_path / "probe"
    probe.mkdir()
    try:
        result = _in_mount_namespace(f"mount -t tmpfs -o size=64k tmpfs {probe}")
    except OSError as err:
        pytest.skip(f"unshare is not available here ({err})")
    if result.returncode != 0:
        pytest.skip(f"mounting is not allowed here (unshare -m + mount: {result.stderr.strip()})")


def test_a_full_tmpfs_is_one_line_and_leaves_the_previous_set(run_copy, tmp_path):
    _mounts_allowed(tmp_path)
    cfg, run = run_copy
    used = sum(p.stat().st_size for p in run.rglob("*") if p.is_file())
    disk = tmp_path / "disk"
    disk.mkdir()
    # room for the run and 16 KiB more: the next nominal.h5 does not fit
    script = (f"mount -t tmpfs -o size={used + (16 << 10)} tmpfs {disk} && cp -a {run} {disk}/run && "
              f"{sys.executable} -m soc_cli optimize --config {cfg} --run-dir {disk}/run --seed 5 --quiet; "
              f"echo rc=$?; {sys.executable} -c 'import hashlib, pathlib, json; r = pathlib.Path(\"{disk}/run\"); "
              f"print(json.dumps({{str(p.relative_to(r)): hashlib.sha256(p.read_bytes()).hexdigest() "
              f"for p in sorted(r.rglob(\"*\")) if p.is_file() and p.name != \"{LOCK_NAME}\"}}))'")
    result = _in_mount_namespace(script)
    out = result.stdout.splitlines()
    assert "rc=2" in out, (result.stdout, result.stderr)
    line = _one_line(subprocess.CompletedProcess([], 0, "", result.stderr))
    assert "No space left on device (ENOSPC)" in line and "nothing was replaced" in line, line
    import json

    assert json.loads(out[-1]) == snapshot(run), "the previous set is intact and no temporary is left"


def test_a_read_only_run_directory_is_one_line(run_copy, tmp_path):
    """chmod does not stop root: a read-only bind mount in a private mount namespace does."""
    _mounts_allowed(tmp_path)
    cfg, run = run_copy
    before = snapshot(run)
    for argv in (f"report {run}", f"evaluate --config {cfg} --run-dir {run} --quiet",
                 f"run --config {cfg} --run-dir {run} --quiet --force"):
        result = _in_mount_namespace(f"mount --bind -o ro {run} {run} && {sys.executable} -m soc_cli {argv}")
        assert result.returncode == 2, (argv, result.stderr)
        line = _one_line(subprocess.CompletedProcess([], 0, "", result.stderr))
        assert str(run) in line and ("Read-only file system" in line or "not writable" in line), line
    assert snapshot(run) == before and _leftovers(run) == []
    # a reader works on a read-only directory
    result = _in_mount_namespace(f"mount --bind -o ro {run} {run} && {sys.executable} -m soc_cli inspect "
                                 f"{run}/evaluation.h5 --no-config-yaml")
    assert result.returncode == 0, result.stderr


def test_a_figures_path_that_is_a_file_is_one_line_and_nothing_is_replaced(run_copy, tmp_path):
    cfg, run = run_copy
    (run / "figures").write_text("not a directory")
    before = snapshot(run)
    cfg2 = write_yaml(tmp_path / "figs.yaml", tiny_config(evaluate={"figures": True}))
    for argv in (["evaluate", "--config", cfg2, "--run-dir", run, "--quiet", "--force"], ["report", run]):
        result = invoke(*argv)
        assert result.exit_code == 2, result.output
        line = _one_line(result)
        assert f"{run / 'figures'}: is a file, not a directory" in line and "nothing was replaced" in line, line
        assert snapshot(run) == before and _leftovers(run) == []


def test_a_run_dir_below_a_file_is_one_line(run_copy):
    cfg, run = run_copy
    result = invoke("optimize", "--config", cfg, "--run-dir", run / "nominal.h5" / "sub", "--quiet")
    assert result.exit_code == 2
    assert f"{run / 'nominal.h5'} is a file, not a directory" in _one_line(result)
