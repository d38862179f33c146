"""Hostile and damaged artifacts: exit 2 with one line, in bounded time and memory, nothing
rewritten. Each case damages a copy of a complete tiny run and runs the command that reads it."""

from __future__ import annotations

import hashlib
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import h5py
import numpy as np
import pytest

from soc_cli.artifacts import read_artifact
from soc_cli.errors import ArtifactError
from soc_cli.rundir import LOCK_NAME
from tests.clirun import invoke, stderr_of, write_yaml
from tests.tiny import tiny_config

TINY = tiny_config()


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("hostile")
    cfg = write_yaml(root / "tiny.yaml", TINY)
    run = root / "run"
    assert invoke("run", "--config", cfg, "--run-dir", run, "--quiet").exit_code == 0
    return cfg, run


def _replace(name: str, dataset: str, fn: Callable[[np.ndarray], np.ndarray]):
    def damage(run: Path) -> None:
        with h5py.File(run / name, "r+") as fh:
            old, dims = fh[dataset][()], fh[dataset].attrs["dims"]
            del fh[dataset]
            fh[dataset] = fn(old)
            fh[dataset].attrs["dims"] = dims

    return damage


def _del_attr(name: str, key: str):
    def damage(run: Path) -> None:
        with h5py.File(run / name, "r+") as fh:
            del fh.attrs[key]

    return damage


def _set_attr(name: str, key: str, value):
    def damage(run: Path) -> None:
        with h5py.File(run / name, "r+") as fh:
            fh.attrs[key] = value

    return damage


def _external_link(run: Path) -> None:
    with h5py.File(run / "rom.h5", "r+") as fh:
        fh["extra"] = h5py.ExternalLink("/etc/passwd", "/x")


def _soft_link(run: Path) -> None:
    with h5py.File(run / "gains.h5", "r+") as fh:
        fh["K2"] = h5py.SoftLink("/K")


def _external_storage(run: Path) -> None:
    """nominal.h5's u with its bytes in a system file."""
    with h5py.File(run / "nominal.h5", "r+") as fh:
        shape, dims = fh["u"].shape, fh["u"].attrs["dims"]
        del fh["u"]
        fh.create_dataset("u", shape=shape, dtype="f8", external=[("/etc/hostname", 0, h5py.h5f.UNLIMITED)])
        fh["u"].attrs["dims"] = dims


def _sparse_32_gib(run: Path) -> None:
    """evaluation.h5's target claims 2^32 float64 (32 GiB) and stores nothing."""
    with h5py.File(run / "evaluation.h5", "r+") as fh:
        del fh["target"]
        fh.create_dataset("target", shape=(2**32,), dtype="f8")
        fh["target"].attrs["dims"] = "state"


def _yaml_bomb(run: Path) -> None:
    lines = ['a0: &a0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    lines += [f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 9) + "]" for i in range(1, 12)]
    with h5py.File(run / "evaluation.h5", "r+") as fh:
        fh.attrs["config_yaml"] = "\n".join(lines) + "\n"


@dataclass
class Case:
    id: str
    damage: Callable[[Path], None]
    argv: Callable[[Path, Path], list]
    fragments: tuple[str, ...]


def _inspect(name):
    return lambda cfg, run: ["inspect", run / name]


def _report(cfg, run):
    return ["report", run]


CASES = [
    Case("cost-strings-report", _replace("evaluation.h5", "closed_loop/cost", lambda a: np.full(a.shape, b"abc")),
         _report, ("evaluation.h5", "'closed_loop/cost' is not numeric")),
    Case("cost-strings-inspect", _replace("evaluation.h5", "closed_loop/cost", lambda a: np.full(a.shape, b"abc")),
         _inspect("evaluation.h5"), ("'closed_loop/cost' is not numeric",)),
    Case("cost-wrong-length", _replace("evaluation.h5", "oracle/cost", lambda a: a[:-3]),
         _report, ("'oracle/cost'", "47 runs", "runs says 50")),
    Case("missing-markov-error-inspect", _del_attr("rom.h5", "markov_rel_error"), _inspect("rom.h5"),
         ("rom.h5", "attribute 'markov_rel_error' is missing", "soc identify")),
    Case("missing-markov-error-evaluate", _del_attr("rom.h5", "markov_rel_error"),
         lambda cfg, run: ["evaluate", "--config", cfg, "--run-dir", run, "--quiet"],
         ("rom.h5", "attribute 'markov_rel_error' is missing")),
    Case("missing-cost-attr", _del_attr("nominal.h5", "cost"), _inspect("nominal.h5"),
         ("nominal.h5", "attribute 'cost' is missing")),
    Case("attr-wrong-type", _set_attr("rom.h5", "wall_time_s", "soon"), _report,
         ("rom.h5", "attribute 'wall_time_s' should be a number", "str")),
    Case("runs-attr-string", _set_attr("evaluation.h5", "runs", "many"), _inspect("evaluation.h5"),
         ("attribute 'runs' should be an int",)),
    Case("huge-order-inspect", _replace("rom.h5", "order", lambda a: np.full(a.shape, 10**12, dtype=np.int64)),
         _inspect("rom.h5"), ("rom.h5", "dataset 'order'", "outside [0, r =")),
    Case("huge-order-report", _replace("rom.h5", "order", lambda a: np.full(a.shape, 10**12, dtype=np.int64)),
         _report, ("dataset 'order'", "1e+12")),
    Case("huge-order-design", _replace("rom.h5", "order", lambda a: np.full(a.shape, 10**12, dtype=np.int64)),
         lambda cfg, run: ["design", "--config", cfg, "--run-dir", run, "--quiet", "--force"],
         ("dataset 'order'",)),
    Case("external-link", _external_link, _inspect("rom.h5"), ("'extra' is an external link", "/etc/passwd")),
    Case("soft-link", _soft_link, _inspect("gains.h5"), ("'K2' is a soft link",)),
    Case("external-storage", _external_storage,
         lambda cfg, run: ["identify", "--config", cfg, "--run-dir", run, "--quiet"],
         ("nominal.h5", "dataset 'u' keeps its bytes outside the file", "/etc/hostname")),
    Case("sparse-32-gib-report", _sparse_32_gib, _report, ("'target' claims 32.0 GiB", "stores only 0 bytes")),
    Case("sparse-32-gib-inspect", _sparse_32_gib, _inspect("evaluation.h5"), ("'target' claims 32.0 GiB",)),
    Case("yaml-bomb", _yaml_bomb, _report, ("config_yaml: line", "a YAML bomb?", "not a config soc wrote")),
]


def _snapshot(run: Path) -> dict[str, str]:
    return {str(p.relative_to(run)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(run.rglob("*")) if p.is_file() and p.name != LOCK_NAME}


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_hostile_artifact(case: Case, base, tmp_path):
    cfg, source = base
    run = tmp_path / "run"
    shutil.copytree(source, run)
    case.damage(run)
    before = _snapshot(run)
    t0 = time.perf_counter()
    result = invoke(*case.argv(cfg, run))
    seconds = time.perf_counter() - t0
    err = stderr_of(result)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert result.exit_code == 2, result.output
    assert len(lines) == 1 and "Traceback" not in result.output, err
    for fragment in case.fragments:
        assert fragment in err, (fragment, err)
    assert _snapshot(run) == before
    assert not [p for p in run.rglob("*") if ".tmp." in p.name]
    assert seconds < 10, seconds


def test_a_newer_schema_is_never_overwritten_without_force(base, tmp_path):
    cfg, source = base
    run = tmp_path / "run"
    shutil.copytree(source, run)
    with h5py.File(run / "nominal.h5", "r+") as fh:
        fh.attrs["schema"] = "soc/nominal/7"
    before = (run / "nominal.h5").read_bytes()
    for argv in (["run", "--config", cfg, "--run-dir", run, "--quiet"],
                 ["optimize", "--config", cfg, "--run-dir", run, "--quiet"]):
        result = invoke(*argv)
        assert result.exit_code == 2, result.output
        assert "made by a newer soc (schema 'soc/nominal/7'" in stderr_of(result) and "--force" in stderr_of(result)
        assert (run / "nominal.h5").read_bytes() == before
    result = invoke("run", "--config", cfg, "--run-dir", run, "--quiet", "--force")
    assert result.exit_code == 0, result.output
    assert read_artifact(run / "nominal.h5", "nominal").attrs["schema"] == "soc/nominal/1"


def test_a_read_is_bounded_before_anything_is_loaded(base):
    _, run = base
    with pytest.raises(ArtifactError, match=r"rom\.h5: reading it would load .* more than the 1000 bytes"):
        read_artifact(run / "rom.h5", "rom", budget=1000)
    read_artifact(run / "rom.h5", "rom")                 # within the default budget
