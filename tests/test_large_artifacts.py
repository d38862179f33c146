"""Large artifacts written without holding them whole in memory: evaluate's state-sized results
spilled to disk per controller (stages/evaluate.py SPILL_BYTES) and an artifact written straight
into the staging directory (stages/common.py DIRECT_BYTES) give the very datasets, checksums and
summary of the in-memory path (the truth: that path, which every other test exercises); a file
the disk or the file-size limit cannot take is one clear line, nothing written."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import h5py
import numpy as np
import pytest

from soc_cli import artifacts
from soc_cli.stages import common, evaluate
from tests.clirun import copy_of, finished_run, invoke
from tests.tiny import tiny_config


def _datasets(path: Path) -> dict[str, tuple[np.ndarray, str]]:
    out = {}
    with h5py.File(path, "r") as fh:
        fh.visititems(lambda k, v: out.__setitem__(k, (v[()], v.attrs["sha256"]))
                      if isinstance(v, h5py.Dataset) else None)
    return out


def _spilled_copy(tmp_path: Path, monkeypatch) -> tuple[Path, Path, Path]:
    """A finished run (in memory), a copy of it, and every artifact to be spilled and written
    straight to disk from now on: ``(config, run, copy)``."""
    (tmp_path / "a").mkdir()
    cfg, run = finished_run(tmp_path / "a", tiny_config())
    (tmp_path / "b").mkdir()
    _, other = copy_of((cfg, run), tmp_path / "b")
    monkeypatch.setattr(evaluate, "SPILL_BYTES", 0)
    monkeypatch.setattr(common, "DIRECT_BYTES", 0)
    monkeypatch.setattr(artifacts, "_COPY_BYTES", 1000)    # blocks of a few rows, the last one short
    return cfg, run, other


def test_spilled_and_direct_writes_give_the_in_memory_artifacts(tmp_path, monkeypatch):
    cfg, run, other = _spilled_copy(tmp_path, monkeypatch)
    result = invoke("run", "--config", cfg, "--run-dir", other, "--quiet", "--force")
    assert result.exit_code == 0, result.output
    for name in ("nominal.h5", "rom.h5", "gains.h5", "evaluation.h5"):
        want, got = _datasets(run / name), _datasets(other / name)
        assert want.keys() == got.keys() and want
        for key, (array, sha) in want.items():
            assert np.array_equal(got[key][0], array) and got[key][0].dtype == array.dtype, key
            assert got[key][1] == sha, key
    summary = [json.loads((d / "summary.json").read_text()) for d in (run, other)]
    for s in summary:
        s.pop("timing_s"), s.pop("model_time_s")
        for c in s["controllers"].values():
            c.pop("seconds")
    assert summary[0] == summary[1]
    assert not [p for p in other.rglob("*") if ".tmp." in p.name]       # the spill left nothing


def test_a_direct_write_the_file_size_limit_cannot_take_is_refused_before_writing(tmp_path):
    script = textwrap.dedent(f"""
        import resource, signal, numpy as np
        from pathlib import Path
        from soc_cli.artifacts import Provenance, build_artifact_file
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (1 << 20, 1 << 20))
        path = Path({str(tmp_path / "big.h5")!r})
        try:
            build_artifact_file(path, "nominal", {{"x": (np.zeros((300, 1000)), "time,state")}}, {{}},
                                Provenance("", "", None, {{}}))
        except OSError as err:
            print("refused", err.errno, path.exists())
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60,
                          env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
    import errno
    assert proc.stdout.split() == ["refused", str(errno.EFBIG), "False"], proc.stdout + proc.stderr


def test_a_direct_write_refused_is_one_line_and_stages_nothing(tmp_path, monkeypatch):
    """Publication.add_file: the space check's OSError is the one-line ArtifactError of any
    write failure, and the staging is dropped."""
    import errno

    import pytest

    from soc_cli import artifacts
    from soc_cli.errors import ArtifactError
    from soc_cli.rundir import Publication

    monkeypatch.setattr(artifacts.os, "statvfs", lambda path: os.statvfs_result((4096, 4096, 1, 1, 0, 1, 1, 1, 0, 255)))
    pub = Publication(tmp_path, "optimize")
    with pytest.raises(ArtifactError) as err:
        pub.add_file("nominal.h5", lambda path: artifacts.build_artifact_file(
            path, "nominal", {"x": (np.zeros((10, 1000)), "time,state")}, {}, artifacts.Provenance("", "", None, {})))
    assert str(err.value) == (f"{tmp_path / 'nominal.h5'}: cannot be written "
                              f"({os.strerror(errno.ENOSPC)} (ENOSPC)); nothing was replaced")
    assert list(tmp_path.iterdir()) == []


def test_the_spill_file_becomes_the_artifact_without_a_copy(tmp_path, monkeypatch):
    """Every state-sized dataset is the spill's own, under its artifact name: the spill file is
    moved into place (no dataset copied row by row), and what it holds is the in-memory path's."""
    from soc_cli import artifacts

    cfg, run, other = _spilled_copy(tmp_path, monkeypatch)

    def no_copy(*args, **kwargs):
        raise AssertionError("a spilled dataset was copied")

    monkeypatch.setattr(artifacts, "_copy_rows", no_copy)
    result = invoke("evaluate", "--config", cfg, "--run-dir", other, "--quiet", "--force")
    assert result.exit_code == 0, result.output
    want, got = _datasets(run / "evaluation.h5"), _datasets(other / "evaluation.h5")
    assert want.keys() == got.keys()
    for key, (array, sha) in want.items():
        assert np.array_equal(got[key][0], array) and got[key][1] == sha, key
    assert not artifacts._SPILLS
    assert not [p for p in other.rglob("*") if ".tmp." in p.name]


def test_a_failed_evaluate_leaves_no_spill_file(tmp_path, monkeypatch):
    """The first controller's results are spilled, the second diverges: one line, exit 2, the
    published set untouched and no temporary left in the run directory."""
    from soc_cli import artifacts
    from soc_cli.errors import NumericalError

    cfg, run = finished_run(tmp_path, tiny_config())
    before = (run / "evaluation.h5").read_bytes()
    monkeypatch.setattr(evaluate, "SPILL_BYTES", 0)
    calls = []
    real = evaluate.simulate

    def second_diverges(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise NumericalError("the run diverged")
        return real(*args, **kwargs)

    monkeypatch.setattr(evaluate, "simulate", second_diverges)
    result = invoke("evaluate", "--config", cfg, "--run-dir", run, "--quiet", "--force")
    assert result.exit_code == 2 and "diverged" in result.output, result.output
    assert len(calls) == 2
    assert (run / "evaluation.h5").read_bytes() == before
    assert not artifacts._SPILLS
    assert not [p for p in run.rglob("*") if ".tmp." in p.name]


def test_a_spill_the_disk_cannot_take_is_one_line_and_leaves_nothing(tmp_path, monkeypatch):
    from soc_cli import artifacts

    cfg, run = finished_run(tmp_path, tiny_config())
    before = (run / "evaluation.h5").read_bytes()
    monkeypatch.setattr(evaluate, "SPILL_BYTES", 0)
    monkeypatch.setattr(artifacts.os, "statvfs", lambda path: os.statvfs_result((4096, 4096, 1, 1, 0, 1, 1, 1, 0, 255)))
    result = invoke("evaluate", "--config", cfg, "--run-dir", run, "--quiet", "--force")
    assert result.exit_code == 2, result.output
    assert len(result.output.strip().splitlines()) == 1 and "No space left" in result.output, result.output
    assert (run / "evaluation.h5").read_bytes() == before
    assert not [p for p in run.rglob("*") if ".tmp." in p.name]


@pytest.fixture(scope="module")
def drawn_run(tmp_path_factory):
    """A finished run of the tiny config with its report drawn (shared, read only: copy it)."""
    root = tmp_path_factory.mktemp("drawn")
    return finished_run(root, tiny_config(evaluate={"figures": True}))


def _aside_threads() -> list[str]:
    import threading

    return [t.name for t in threading.enumerate() if t.name == "soc-aside"]


def test_a_large_artifact_is_hashed_while_its_report_is_drawn(tmp_path, monkeypatch, drawn_run):
    """evaluation.h5 written straight to disk: the report is drawn from it while its sha256 and
    fsync run (render sees no hash yet), and the manifest then records the file's own sha256
    (the truth: hashlib over the published bytes), hashed in blocks with a short last one."""
    import hashlib

    from soc_cli import rundir
    from soc_cli.rundir import published

    cfg, run = copy_of(drawn_run, tmp_path)
    monkeypatch.setattr(evaluate, "SPILL_BYTES", 0)
    monkeypatch.setattr(common, "DIRECT_BYTES", 0)
    monkeypatch.setattr(rundir, "_HASH_BLOCK", 1000)
    seen = []
    real = evaluate.read_artifact

    def recording(path, kind, **kwargs):
        if kind == "evaluation":
            seen.append(kwargs.get("hashed"))
        return real(path, kind, **kwargs)

    monkeypatch.setattr(evaluate, "read_artifact", recording)
    result = invoke("evaluate", "--config", cfg, "--run-dir", run, "--quiet", "--force")
    assert result.exit_code == 0, result.output
    assert seen == [""]                       # drawn before the hash was known
    data = (run / "evaluation.h5").read_bytes()
    assert len(data) % 1000 != 0
    assert published(run)["evaluation.h5"] == hashlib.sha256(data).hexdigest()
    assert (run / "report.md").is_file() and list((run / "figures").glob("*.png"))
    assert _aside_threads() == []
    report = invoke("report", run)             # the recorded hash holds: the report reads it back
    assert report.exit_code == 0, report.output


def test_a_write_back_that_fails_while_the_report_is_drawn_is_one_line_and_publishes_nothing(tmp_path, monkeypatch,
                                                                                           drawn_run):
    import errno

    from soc_cli import rundir

    cfg, run = copy_of(drawn_run, tmp_path)
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    monkeypatch.setattr(evaluate, "SPILL_BYTES", 0)
    monkeypatch.setattr(common, "DIRECT_BYTES", 0)
    real = os.fsync

    def failing(fd):
        if os.readlink(f"/proc/self/fd/{fd}").endswith("evaluation.h5"):
            raise OSError(errno.EIO, os.strerror(errno.EIO))
        return real(fd)

    monkeypatch.setattr(rundir.os, "fsync", failing)
    result = invoke("evaluate", "--config", cfg, "--run-dir", run, "--quiet", "--force")
    assert result.exit_code == 2
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and "evaluation.h5: cannot be written" in lines[0] and "EIO" in lines[0], result.output
    assert "nothing was replaced" in lines[0]
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == before
    assert not [p for p in run.iterdir() if p.name.startswith(rundir._STAGING)]     # no staging left
    assert _aside_threads() == []


def test_a_publication_dropped_while_hashing_leaves_no_thread_and_no_staging(tmp_path, monkeypatch):
    from soc_cli import rundir
    from soc_cli.rundir import Publication

    monkeypatch.setattr(rundir, "_HASH_BLOCK", 1 << 12)
    pub = Publication(tmp_path, "optimize")
    staged = pub.add_file("nominal.h5", lambda path: path.write_bytes(os.urandom(1 << 22)), settle_later=True)
    assert staged.is_file() and "nominal.h5" not in pub.members
    pub.discard()
    assert _aside_threads() == [] and list(tmp_path.iterdir()) == []


def test_the_file_hash_in_blocks_is_hashlibs_and_stops_when_told(tmp_path, monkeypatch):
    import hashlib
    import threading

    from soc_cli import rundir

    monkeypatch.setattr(rundir, "_HASH_BLOCK", 4096)
    for size in (0, 1, 4095, 4096, 4097, 3 * 4096 + 17):
        data = os.urandom(size)
        path = tmp_path / f"f{size}"
        path.write_bytes(data)
        fd = os.open(path, os.O_RDONLY)
        try:
            assert rundir._file_sha256(fd) == hashlib.sha256(data).hexdigest(), size
            stop = threading.Event()
            stop.set()
            assert rundir._file_sha256(fd, stop) == ""
        finally:
            os.close(fd)
