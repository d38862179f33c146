"""A real stage killed (SIGKILL) while it writes its artifact never damages the artifact.

``python -m soc_cli optimize`` runs in a subprocess over a run directory that already holds a
good ``nominal.h5``. A small wrapper makes the write slow (it patches, inside the child only,
``h5py.File.flush`` or the final ``os.replace`` to sleep); the test waits for the writer's
temporary ``.nominal.h5.tmp.<pid>`` to appear and kills the process. The real name must still
hold the old artifact byte for byte, and the next stage must clean the leftover and succeed.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import yaml

from soc_cli.artifacts import clean_temporaries, read_artifact
from tests.clirun import invoke
from tests.tiny import tiny_config

ROOT = Path(__file__).resolve().parents[1]

TINY = tiny_config()

# Runs `python -m soc_cli ARGS...` with one slow point in the artifact write; touches MARKER on
# reaching it.
WRAPPER = textwrap.dedent(
    """
    import os, runpy, sys, time

    import h5py

    point, marker = sys.argv[1], sys.argv[2]
    sys.argv = ["soc", *sys.argv[3:]]


    def reached():
        open(marker, "w").close()

    if point == "flush":          # inside the HDF5 write, before anything is flushed
        original_flush = h5py.File.flush

        def slow_flush(self):
            reached()
            time.sleep(60)
            return original_flush(self)

        h5py.File.flush = slow_flush
    elif point == "replace":      # the temporary is complete and fsynced, not yet renamed
        original_replace = os.replace

        def slow_replace(src, dst, *args, **kwargs):
            if ".tmp." in os.fspath(src):
                reached()
                time.sleep(60)
            return original_replace(src, dst, *args, **kwargs)

        os.replace = slow_replace
    else:
        raise SystemExit(f"unknown point {point}")
    runpy.run_module("soc_cli", run_name="__main__", alter_sys=True)
    """
)




@pytest.mark.parametrize("point", ["flush", "replace"])
def test_sigkill_while_writing_keeps_the_old_artifact(tmp_path, point):
    config = tmp_path / "tiny.yaml"
    config.write_text(yaml.safe_dump(TINY, sort_keys=False))
    run = tmp_path / "run"
    result = invoke("optimize", "--config", config, "--run-dir", run, "--quiet")
    assert result.exit_code == 0, result.output
    good = run / "nominal.h5"
    old_bytes = good.read_bytes()
    old_mtime = good.stat().st_mtime_ns

    wrapper = tmp_path / "slow_write.py"
    wrapper.write_text(WRAPPER)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    marker = tmp_path / "slow-point-reached"
    proc = subprocess.Popen(
        [sys.executable, str(wrapper), point, str(marker), "optimize", "--config", str(config), "--run-dir", str(run),
         "--seed", "5", "--quiet"],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )
    tmp = run / f".nominal.h5.tmp.{proc.pid}"
    try:
        deadline = time.monotonic() + 15
        while not (tmp.exists() and marker.exists()):
            if proc.poll() is not None:
                out, err = proc.communicate()
                pytest.fail(f"the writer exited ({proc.returncode}) before its temporary appeared:\n{err.decode()}")
            if time.monotonic() > deadline:
                pytest.fail(f"the temporary ({tmp.exists()}) or the slow point ({marker.exists()}) never came")
            time.sleep(0.005)
        # While the writer lives, its temporary is not anybody's leftover.
        assert tmp not in clean_temporaries(run)
        assert tmp.exists()
        assert proc.poll() is None, "the writer finished before it could be killed"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL

    # The real name still holds the old artifact, byte for byte; the leftover is still there.
    assert good.read_bytes() == old_bytes
    assert good.stat().st_mtime_ns == old_mtime
    art = read_artifact(good, "nominal")
    assert art.attrs["seed"] == 0
    assert tmp.exists(), "SIGKILL cannot clean up: the temporary must be left behind"

    # The next stage cleans the dead writer's temporary and succeeds on the old nominal.
    result = invoke("identify", "--config", config, "--run-dir", run, "--quiet")
    assert result.exit_code == 0, result.output
    assert not tmp.exists()
    assert not [p for p in run.iterdir() if ".tmp." in p.name]
    assert good.read_bytes() == old_bytes
    read_artifact(run / "rom.h5", "rom")
