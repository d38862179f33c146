"""Same config and seed -> the same bits, whatever the batch sizes; seeds and configs are recorded.

The batch sizes (``optimize.batch_size``, ``identify.batch_size``, ``evaluate.batch_size``) are
a memory knob: they decide how many rollouts go into one ``model.step`` call and must never
change a result. Only ``steps_history`` (real black-box work, which chunking legitimately
repeats) may differ.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import yaml

from tests.clirun import invoke
from tests.tiny import tiny_config
from soc_cli.config import load_config
from soc_cli.stages import run_optimize, run_pipeline

TINY = tiny_config(evaluate={"runs": 120})
M = TINY["optimize"]["ensemble_size"]
KINDS = ("nominal", "rom", "gains", "evaluation")

BATCHES = {
    "default": {},
    # one candidate per optimize chunk, identify and evaluate split into uneven chunks
    "small": {"optimize.batch_size": 2 * (M + 1), "identify.batch_size": 7, "evaluate.batch_size": 50},
    "odd": {"optimize.batch_size": 3 * (M + 1) + 2, "identify.batch_size": 1, "evaluate.batch_size": 7},
}




@pytest.fixture(scope="module")
def config_path(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("cfg") / "tiny.yaml"
    path.write_text(yaml.safe_dump(TINY, sort_keys=False))
    return path


def run_with(config_path: Path, run_dir: Path, **overrides) -> Path:
    cfg = load_config(config_path).with_overrides(**overrides)
    run_pipeline(cfg, run_dir)
    return run_dir


@pytest.fixture(scope="module")
def runs(config_path, tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("repro")
    out = {name: run_with(config_path, root / name, **batch) for name, batch in BATCHES.items()}
    out["again"] = run_with(config_path, root / "again")
    return out


def datasets(run_dir: Path) -> dict[str, np.ndarray]:
    """Every dataset of every artifact, keyed ``kind:/path``."""
    out: dict[str, np.ndarray] = {}
    for kind in KINDS:
        with h5py.File(run_dir / f"{kind}.h5", "r") as fh:
            def visit(name, item, kind=kind):
                if isinstance(item, h5py.Dataset):
                    out[f"{kind}:/{name}"] = item[()]
            fh.visititems(visit)
    return out


def file_sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.mark.parametrize("variant", ["small", "odd"])
def test_batch_sizes_do_not_change_a_bit(runs, variant):
    ref, other = datasets(runs["default"]), datasets(runs[variant])
    assert set(ref) == set(other)
    assert len(ref) > 20  # nominal, rom, gains and three evaluation groups
    for name in ref:
        if name == "nominal:/steps_history":
            continue
        a, b = ref[name], other[name]
        assert a.dtype == b.dtype and a.shape == b.shape, name
        assert np.array_equal(a, b), f"{name} differs with batch sizes {BATCHES[variant]}"
    s_ref, s_other = ref["nominal:/steps_history"], other["nominal:/steps_history"]
    assert s_ref.shape == s_other.shape
    assert np.all(np.diff(s_ref) >= 0) and np.all(np.diff(s_other) >= 0)
    assert np.all(s_other >= s_ref)
    # the summary's headline numbers come from the same bits
    summary = [json.loads((runs[n] / "summary.json").read_text()) for n in ("default", variant)]
    for part in summary:  # wall times differ from run to run
        for metrics in part["controllers"].values():
            metrics.pop("seconds")
    assert summary[0]["controllers"] == summary[1]["controllers"]
    assert summary[0]["rom"] == summary[1]["rom"]


def test_the_chunked_runs_really_chunked(runs):
    """Guard the test above: the small optimize batch did repeat work (more model steps)."""
    with h5py.File(runs["default"] / "nominal.h5") as a, h5py.File(runs["small"] / "nominal.h5") as b:
        assert b.attrs["model_steps"] > a.attrs["model_steps"]


def test_same_config_twice_is_identical(runs):
    a, b = datasets(runs["default"]), datasets(runs["again"])
    assert set(a) == set(b)
    for name in a:
        assert np.array_equal(a[name], b[name]), name
    for kind in KINDS:
        with h5py.File(runs["default"] / f"{kind}.h5") as fa, h5py.File(runs["again"] / f"{kind}.h5") as fb:
            assert fa.attrs["config_sha256"] == fb.attrs["config_sha256"], kind
            assert fa.attrs["config_yaml"] == fb.attrs["config_yaml"], kind


def test_another_optimize_seed_differs(config_path, runs, tmp_path):
    cfg = load_config(config_path).with_overrides(**{"optimize.seed": 1})
    run_optimize(cfg, tmp_path)
    a = datasets(runs["default"])
    with h5py.File(tmp_path / "nominal.h5") as fh:
        b = {name: fh[name][()] for name in ("belief_std", "belief_mean", "cost_history", "u")}
        assert fh.attrs["seed"] == 1
    assert not np.array_equal(a["nominal:/belief_std"], b["belief_std"])
    assert not np.array_equal(a["nominal:/belief_mean"], b["belief_mean"])
    assert not np.array_equal(a["nominal:/cost_history"], b["cost_history"])


def test_evaluate_seed_changes_only_the_evaluation(config_path, runs, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(runs["default"], run)
    upstream = {k: file_sha(run / f"{k}.h5") for k in ("nominal", "rom", "gains")}
    result = invoke("evaluate", "--config", config_path, "--run-dir", run, "--seed", 7, "--quiet")
    assert result.exit_code == 0, result.output
    assert {k: file_sha(run / f"{k}.h5") for k in upstream} == upstream
    old, new = datasets(runs["default"]), datasets(run)
    for name in old:
        if name.startswith("evaluation:/") and name.endswith("/cost"):
            assert not np.array_equal(old[name], new[name]), name
        if not name.startswith("evaluation:/"):
            assert np.array_equal(old[name], new[name]), name
    with h5py.File(run / "evaluation.h5") as fh:
        assert fh.attrs["seed"] == 7
        assert yaml.safe_load(fh.attrs["config_yaml"])["evaluate"]["seed"] == 7
    # the same seed again gives the same evaluation
    again = tmp_path / "again"
    shutil.copytree(runs["default"], again)
    assert invoke("evaluate", "--config", config_path, "--run-dir", again, "--seed", 7, "--quiet").exit_code == 0
    newer = datasets(again)
    for name in new:
        assert np.array_equal(new[name], newer[name]), name


@pytest.mark.parametrize("kind", KINDS)
def test_seed_and_resolved_config_are_stored_and_shown(config_path, runs, kind):
    cfg = load_config(config_path)
    path = runs["default"] / f"{kind}.h5"
    with h5py.File(path) as fh:
        stored = yaml.safe_load(fh.attrs["config_yaml"])
        seed = int(fh.attrs["seed"])
        assert isinstance(fh.attrs["config_sha256"], str) and len(fh.attrs["config_sha256"]) == 64
        upstream = json.loads(fh.attrs["upstream_sha256"])
    assert stored == cfg.resolved()
    expected_seed = {"nominal": cfg.optimize.seed, "evaluation": cfg.evaluate.seed}.get(kind)
    if expected_seed is not None:
        assert seed == expected_seed
    for name, sha in upstream.items():
        assert file_sha(runs["default"] / name) == sha, f"{kind}: upstream {name}"

    result = invoke("inspect", path)
    assert result.exit_code == 0, result.output
    assert f"seed {seed}" in result.output
    assert "resolved config:" in result.output
    shown = result.output.split("resolved config:", 1)[1]
    assert yaml.safe_load("\n".join(line[2:] for line in shown.strip("\n").splitlines())) == cfg.resolved()
    hidden = invoke("inspect", path, "--no-config-yaml")
    assert hidden.exit_code == 0 and "resolved config:" not in hidden.output
