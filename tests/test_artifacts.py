"""Artifacts: round trips, provenance, atomic writes (simulated and real crashes), validating reads."""

import hashlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from soc_cli import __version__, artifacts
from soc_cli.artifacts import (
    Provenance,
    clean_temporaries,
    file_sha256,
    read_artifact,
    write_artifact,
    write_text_atomic,
)
from soc_cli.errors import ArtifactError

N, R, N_U, N_Y = 6, 3, 2, 4
PROV = Provenance(
    config_yaml="model:\n  name: heat1d\n",
    config_sha256="ab" * 32,
    seed=7,
    upstream_sha256={"rom.h5": "cd" * 32},
)


def _gains(seed=0):
    rng = np.random.default_rng(seed)
    return {
        "L": (rng.standard_normal((N, N_U, R)), "time,input,rom"),
        "K": (rng.standard_normal((N + 1, R, N_Y)), "time,rom,output"),
        "S": (rng.standard_normal((N + 1, R, R)), "time,rom,rom"),
        "P": (rng.standard_normal((N + 1, R, R)), "time,rom,rom"),
    }


def _write_gains(path, seed=0, marker="old"):
    return write_artifact(path, "gains", _gains(seed), {"marker": marker, "order": 3}, PROV)


def _temporaries(directory):
    return [p for p in Path(directory).iterdir() if ".tmp." in p.name]


# --- round trip ---------------------------------------------------------------------------


def test_gains_round_trip_with_provenance(tmp_path):
    path = tmp_path / "gains.h5"
    data = _gains(1)
    assert write_artifact(path, "gains", data, {"marker": "x", "order": 3}, PROV) == path
    art = read_artifact(path, "gains")
    assert art.kind == "gains" and art.path == path
    for name, (array, _) in data.items():
        assert art[name].dtype == np.float64
        np.testing.assert_array_equal(art[name], array)
    a = art.attrs
    assert a["schema"] == "soc/gains/1"
    assert a["soc_version"] == __version__
    assert a["config_yaml"] == PROV.config_yaml and a["config_sha256"] == PROV.config_sha256
    assert a["seed"] == 7 and a["marker"] == "x" and a["order"] == 3
    assert art.upstream == {"rom.h5": "cd" * 32}
    created = np.datetime64(a["created"].replace("+00:00", ""))
    assert abs(created - np.datetime64("now")) < np.timedelta64(5, "m")
    with h5py.File(path, "r") as fh:
        for name, (_, dims) in data.items():
            assert fh[name].attrs["dims"] == dims


def test_arrays_are_stored_as_float64_and_groups_round_trip(tmp_path):
    path = tmp_path / "evaluation.h5"
    x = np.arange(12, dtype=np.float32).reshape(4, 3)
    datasets = {"closed_loop": {"state_mean": (x, "time,state"),
                                "in_band": (np.array([True, False]), "run")}}
    write_artifact(path, "evaluation", datasets, {"runs": 2}, Provenance("a: 1\n", "0" * 64, None, {}))
    art = read_artifact(path, "evaluation")
    group = art["closed_loop"]
    assert group["state_mean"].dtype == np.float64
    np.testing.assert_array_equal(group["state_mean"], x)
    np.testing.assert_array_equal(group["in_band"], [True, False])
    assert "seed" not in art.attrs and art.upstream == {}  # no seed given: none recorded (never -1)
    with h5py.File(path, "r") as fh:
        assert fh["closed_loop/state_mean"].attrs["dims"] == "time,state"
        assert fh["closed_loop/in_band"].attrs["dims"] == "run"


def test_file_sha256_is_the_hash_of_the_bytes(tmp_path):
    path = _write_gains(tmp_path / "gains.h5")
    assert file_sha256(path) == hashlib.sha256(path.read_bytes()).hexdigest()
    big = tmp_path / "big.bin"
    big.write_bytes(os.urandom(3 * (1 << 20) + 17))  # several read blocks
    assert file_sha256(big) == hashlib.sha256(big.read_bytes()).hexdigest()


@pytest.mark.parametrize("aside", [False, True])
def test_a_read_gives_the_hash_of_the_bytes_read(tmp_path, monkeypatch, aside):
    """Small files are hashed before they are read, large ones while (artifacts._HASH_ASIDE_BYTES),
    and large datasets read into arrays faulted in first (_FAULT_ASIDE_BYTES): the same hash, the
    same values, and a published hash that differs still verifies the datasets."""
    path = _write_gains(tmp_path / "gains.h5")
    if aside:
        monkeypatch.setattr(artifacts, "_HASH_ASIDE_BYTES", 0)
        monkeypatch.setattr(artifacts, "_FAULT_ASIDE_BYTES", 0)
    art = read_artifact(path, "gains")
    assert art.sha256 == hashlib.sha256(path.read_bytes()).hexdigest()
    with h5py.File(path, "r") as fh:
        for name in ("L", "K"):
            np.testing.assert_array_equal(art[name], fh[name][()])
            assert art[name].dtype == fh[name].dtype and art[name].shape == fh[name].shape
        L = fh["L"][()]
    with h5py.File(path, "r+") as fh:
        fh["L"][0, 0, 0] = L[0, 0, 0] + 1.0                 # in place: its checksum no longer holds
    with pytest.raises(ArtifactError, match="dataset 'L' does not match its checksum"):
        read_artifact(path, "gains", published="0" * 64)
    read_artifact(path, "gains", published=file_sha256(path))   # the bytes soc published: not verified


@pytest.mark.parametrize("direct", [False, True])
@pytest.mark.parametrize("aside", [False, True])
def test_a_write_records_each_datasets_own_sha256(tmp_path, monkeypatch, direct, aside):
    """Large datasets are hashed on a second thread while HDF5 writes them (_HASH_ASIDE_BYTES;
    0 here: every one), in memory and straight to a file: each dataset's ``sha256`` is hashlib's
    of its stored bytes (the truth: the values read back), and the artifact reads back whole."""
    if aside:
        monkeypatch.setattr(artifacts, "_HASH_ASIDE_BYTES", 0)
    path = tmp_path / "gains.h5"
    if direct:
        artifacts.build_artifact_file(path, "gains", _gains(1), {"marker": "x", "order": 3}, PROV)
    else:
        path.write_bytes(artifacts.build_artifact("gains", _gains(1), {"marker": "x", "order": 3}, PROV))
    with h5py.File(path, "r") as fh:
        names = []
        fh.visititems(lambda k, v: names.append(k) if isinstance(v, h5py.Dataset) else None)
        assert names
        for name in names:
            stored = np.ascontiguousarray(fh[name][()])
            assert fh[name].attrs["sha256"] == hashlib.sha256(stored.tobytes()).hexdigest(), name
    read_artifact(path, "gains", published="0" * 64)      # every checksum verified


@pytest.mark.parametrize("block", [None, 4, 5])
@pytest.mark.parametrize("where, value", [(0, np.nan), (-1, np.inf), (7, -np.inf)])
def test_a_non_finite_value_anywhere_is_refused(tmp_path, monkeypatch, block, where, value):
    """Large datasets are tested block by block (artifacts._FINITE_BLOCK; 4 and 5 here: whole
    blocks and a short last one): the first element, the last and one inside."""
    path = _write_gains(tmp_path / "gains.h5")
    if block is not None:
        monkeypatch.setattr(artifacts, "_FINITE_BLOCK", block)
    with h5py.File(path, "r+") as fh:
        L = fh["L"][()]
        L.reshape(-1)[where] = value
        fh["L"][...] = L
    with pytest.raises(ArtifactError, match="dataset 'L' has non-finite values"):
        read_artifact(path, "gains")


# --- atomicity ----------------------------------------------------------------------------


def test_failure_while_writing_keeps_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    path = _write_gains(tmp_path / "gains.h5")
    old = path.read_bytes()
    real = h5py.Group.create_dataset
    calls = []

    def failing(self, name, *args, **kwargs):
        calls.append(name)
        if len(calls) == 2:
            raise RuntimeError("disk on fire")
        return real(self, name, *args, **kwargs)

    monkeypatch.setattr(h5py.Group, "create_dataset", failing)
    with pytest.raises(RuntimeError, match="disk on fire"):
        _write_gains(path, seed=5, marker="new")
    assert len(calls) == 2
    assert path.read_bytes() == old
    assert _temporaries(tmp_path) == []


def test_bad_dims_fail_the_write_without_touching_the_old_file(tmp_path):
    path = _write_gains(tmp_path / "gains.h5")
    old = path.read_bytes()
    data = _gains(2)
    data["K"] = (data["K"][0][0], "time,rom,output")  # a 2-d array with 3 dims
    with pytest.raises(ValueError, match="dims"):
        write_artifact(path, "gains", data, {}, PROV)
    assert path.read_bytes() == old and _temporaries(tmp_path) == []


def test_failed_rename_of_text_keeps_old_text(tmp_path, monkeypatch):
    path = tmp_path / "summary.json"
    write_text_atomic(path, '{"a": 1}')
    assert json.loads(path.read_text()) == {"a": 1}

    def broken_replace(src, dst):
        raise OSError("rename failed")

    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(ArtifactError, match=r"summary\.json: cannot be written \(rename failed\); nothing was replaced"):
        write_text_atomic(path, '{"a": 2}')
    assert path.read_text() == '{"a": 1}' and _temporaries(tmp_path) == []
    monkeypatch.undo()
    write_text_atomic(path, '{"a": 3}')
    assert path.read_text() == '{"a": 3}' and _temporaries(tmp_path) == []


_CHILD = textwrap.dedent(
    """
    import sys, time
    from collections.abc import Mapping
    import numpy as np
    from soc_cli.artifacts import Provenance, write_artifact

    class Slow(Mapping):
        # 40 datasets of 2 MB, a pause before each: the build takes about 2 s
        names = [f"D{i}" for i in range(40)] + ["L", "K", "S", "P"]
        def __iter__(self):
            return iter(self.names)
        def __len__(self):
            return len(self.names)
        def __getitem__(self, name):
            if name == "D20":
                open(sys.argv[2], "w").close()
            time.sleep(0.05)
            return np.full((1000, 256), 1.0), "time,index"

    prov = Provenance("a: 1\\n", "0" * 64, 1, {})
    write_artifact(sys.argv[1], "gains", Slow(), {"marker": "new"}, prov)
    """
)


def test_sigkill_mid_build_leaves_the_old_file_and_nothing_else(tmp_path):
    """An artifact is built in memory: a writer killed while building leaves no temporary at all."""
    path = _write_gains(tmp_path / "gains.h5")
    old = path.read_bytes()
    marker = tmp_path / "halfway"
    proc = subprocess.Popen([sys.executable, "-c", _CHILD, str(path), str(marker)])
    try:
        deadline = time.monotonic() + 30
        while not marker.exists():
            assert proc.poll() is None, "the writer ended before it could be killed"
            assert time.monotonic() < deadline, "the writer never started building"
            time.sleep(0.01)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert path.read_bytes() == old
    assert read_artifact(path, "gains").attrs["marker"] == "old"
    assert _temporaries(tmp_path) == []


def test_clean_temporaries_removes_every_temporary_and_nothing_else(tmp_path):
    """Called only under the writer lock, so every temporary is a dead writer's (whatever pid or
    namespace made it); other files stay."""
    path = _write_gains(tmp_path / "gains.h5")
    leftovers = [tmp_path / ".gains.h5.tmp.1", tmp_path / ".nominal.h5.tmp.k3j_x9"]
    for p in leftovers:
        p.write_bytes(b"half")
    (tmp_path / "notes.tmp.txt").write_text("not ours")   # not hidden: not a soc temporary
    assert clean_temporaries(tmp_path) == leftovers
    assert _temporaries(tmp_path) == [tmp_path / "notes.tmp.txt"]
    assert read_artifact(path, "gains").attrs["marker"] == "old"
    assert clean_temporaries(tmp_path / "missing") == []


def test_temporaries_cannot_collide(tmp_path, monkeypatch):
    """Two writers that see the same pid (two PID namespaces) still get distinct temporaries:
    the name is random and the file made with O_EXCL."""
    import tempfile

    names = []
    real = tempfile.mkstemp

    def spy(*args, **kwargs):
        fd, name = real(*args, **kwargs)
        names.append(name)
        return fd, name

    monkeypatch.setattr(tempfile, "mkstemp", spy)
    monkeypatch.setattr(os, "getpid", lambda: 1)
    for seed in range(3):
        _write_gains(tmp_path / "gains.h5", seed=seed)
    assert len(set(names)) == 3 and all(".gains.h5.tmp." in n for n in names)
    assert _temporaries(tmp_path) == []


def test_completed_write_replaces_the_old_file(tmp_path):
    path = _write_gains(tmp_path / "gains.h5", seed=0, marker="old")
    _write_gains(path, seed=1, marker="new")
    art = read_artifact(path, "gains")
    assert art.attrs["marker"] == "new"
    np.testing.assert_array_equal(art["L"], _gains(1)["L"][0])
    assert _temporaries(tmp_path) == []


# --- read errors --------------------------------------------------------------------------


def test_read_missing_file(tmp_path):
    with pytest.raises(ArtifactError, match=r"gains\.h5.*not found.*soc design"):
        read_artifact(tmp_path / "gains.h5", "gains")


def test_read_a_directory(tmp_path):
    (tmp_path / "gains.h5").mkdir()
    with pytest.raises(ArtifactError, match="not a file"):
        read_artifact(tmp_path / "gains.h5", "gains")


def test_read_truncated_file(tmp_path):
    path = _write_gains(tmp_path / "gains.h5")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ArtifactError, match=r"gains\.h5"):
        read_artifact(path, "gains")


def test_read_not_hdf5(tmp_path):
    path = tmp_path / "gains.h5"
    path.write_text("model:\n  name: heat1d\n")
    with pytest.raises(ArtifactError, match=r"gains\.h5.*not a readable HDF5"):
        read_artifact(path, "gains")


def test_read_another_kind(tmp_path):
    path = _write_gains(tmp_path / "gains.h5")
    with pytest.raises(ArtifactError, match=r"expected a rom artifact.*soc/gains/1"):
        read_artifact(path, "rom")


def test_read_other_schema_version(tmp_path):
    path = _write_gains(tmp_path / "gains.h5")
    with h5py.File(path, "r+") as fh:
        fh.attrs["schema"] = "soc/gains/2"
    with pytest.raises(ArtifactError, match=r"soc/gains/2.*not supported"):
        read_artifact(path, "gains")


def test_read_missing_dataset(tmp_path):
    path = tmp_path / "gains.h5"
    data = _gains()
    del data["S"]
    write_artifact(path, "gains", data, {}, PROV)
    with pytest.raises(ArtifactError, match=r"dataset 'S' is missing"):
        read_artifact(path, "gains")


def test_read_wrong_dims(tmp_path):
    path = _write_gains(tmp_path / "gains.h5")
    with h5py.File(path, "r+") as fh:
        fh["K"].attrs["dims"] = "time,output,rom"
    with pytest.raises(ArtifactError, match=r"'K' has dims"):
        read_artifact(path, "gains")


def test_read_missing_provenance(tmp_path):
    path = _write_gains(tmp_path / "gains.h5")
    with h5py.File(path, "r+") as fh:
        del fh.attrs["config_sha256"]
    with pytest.raises(ArtifactError, match="config_sha256"):
        read_artifact(path, "gains")


def test_lazy_datasets_read_the_same_values_as_a_full_read(tmp_path):
    from soc_cli.artifacts import LazyArray

    path = tmp_path / "gains.h5"
    _write_gains(path, seed=3)
    full = read_artifact(path, "gains")
    lazy = read_artifact(path, "gains", lazy_bytes=0)
    for name in ("L", "K", "S", "P"):
        a, b = full[name], lazy[name]
        assert isinstance(b, LazyArray) and b.shape == a.shape and b.dtype == a.dtype and len(b) == len(a)
        for index in [(), 0, -1, slice(1, 3), (slice(None), 1), (slice(None, None, 2),), (0, slice(None), 1),
                      np.array([0, 2])]:
            np.testing.assert_array_equal(b[index], a[index])
        np.testing.assert_array_equal(np.asarray(b), a)
    small = read_artifact(path, "gains", lazy_bytes=10**9)   # below the threshold: arrays
    assert all(isinstance(small[n], np.ndarray) for n in ("L", "K", "S", "P"))
