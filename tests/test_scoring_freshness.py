"""Keys that only score runs (facts.SCORING_ONLY: cost.band) make only evaluate stale.

Through the CLI: after a full tiny run, a new band reruns evaluate alone (the other artifacts'
bytes unchanged) and the new evaluation scores with it; a new target still makes optimize stale.
Artifacts hash the band as they always did, so the hash of an unchanged config is unchanged.
"""

from __future__ import annotations

import hashlib
import json

import h5py
import numpy as np
import pytest
import yaml

from soc_cli.artifacts import read_header
from soc_cli.config import load_config, section_hash
from soc_cli.facts import SCORING_ONLY, STAGE, STAGES
from soc_cli.stages.common import staleness
from soc_cli.stages.pipeline import freshness
from tests.clirun import invoke, stderr_of, write_yaml
from tests.tiny import tiny_config

UPSTREAM = ("nominal.h5", "rom.h5", "gains.h5")


def digests(run_dir):
    return {name: hashlib.sha256((run_dir / name).read_bytes()).hexdigest() for name in UPSTREAM}


@pytest.fixture()
def tiny_run(tmp_path):
    cfg = write_yaml(tmp_path / "tiny.yaml", tiny_config(cost={"band": 1.0e3}))
    run_dir = tmp_path / "run"
    result = invoke("run", "--config", cfg, "--run-dir", run_dir, "--quiet")
    assert result.exit_code == 0, result.output
    return cfg, run_dir


def set_cost(cfg, **values):
    data = yaml.safe_load(cfg.read_text())
    data["cost"].update(values)
    write_yaml(cfg, data)


def test_the_fact_names_band_and_only_evaluate_scores():
    assert SCORING_ONLY == {"cost": ("band",)}
    assert [s.name for s in STAGES if s.scores] == ["evaluate"]


def test_a_new_band_reruns_only_evaluate(tiny_run):
    cfg, run_dir = tiny_run
    before = digests(run_dir)
    with h5py.File(run_dir / "evaluation.h5") as fh:
        # every run within 1000 of the target (the field is O(100)): the score to change
        assert all(fh[name]["in_band"][()].all() for name in ("closed_loop", "open_loop", "oracle"))
        assert fh.attrs["band"] == 1.0e3
    set_cost(cfg, band=1.0e-6)
    for name, expected in [("optimize", True), ("identify", True), ("design", True), ("evaluate", False)]:
        fresh, note = freshness(load_config(cfg), run_dir, name)
        assert fresh is expected, (name, note)
    assert note == "config section cost changed since it was made"
    result = invoke("run", "--config", cfg, "--run-dir", run_dir)
    assert result.exit_code == 0, result.output
    lines = result.output.strip().splitlines()
    skipped = [line for line in lines if "fresh, skipped" in line]
    assert [line.split(":")[0] for line in skipped] == ["optimize", "identify", "design"]
    assert any(line.startswith("evaluate:") and "fresh" not in line for line in lines)
    assert digests(run_dir) == before          # nothing upstream was rewritten
    with h5py.File(run_dir / "evaluation.h5") as fh:
        assert fh.attrs["band"] == 1.0e-6
        # the same runs judged against a band no noisy run stays in
        assert not any(fh[name]["in_band"][()].any() for name in ("closed_loop", "open_loop", "oracle"))
    summary = json.loads((run_dir / "summary.json").read_text())
    assert all(c["in_band_fraction"] == 0.0 for c in summary["controllers"].values())
    # a stage run by hand agrees: design's chain is fresh under the new band
    again = invoke("design", "--config", cfg, "--run-dir", run_dir, "--quiet")
    assert again.exit_code == 0, stderr_of(again)


def test_a_new_target_makes_optimize_stale(tiny_run):
    cfg, run_dir = tiny_run
    set_cost(cfg, target=149.0)
    result = invoke("identify", "--config", cfg, "--run-dir", run_dir, "--quiet")
    assert result.exit_code == 2
    assert "nominal.h5: stale — config section cost changed since it was made" in stderr_of(result)
    # a band change together with a real change still names the section
    set_cost(cfg, band=0.7)
    ran = invoke("run", "--config", cfg, "--run-dir", run_dir, "--quiet")
    assert ran.exit_code == 0 and "fresh, skipped" not in ran.output, ran.output


def test_an_unchanged_config_keeps_its_hash_and_a_new_band_moves_it(tiny_run):
    """Artifacts made before the table stay fresh: the band is still in the stored hash."""
    cfg, run_dir = tiny_run
    config = load_config(cfg)
    for facts in STAGES:
        header = read_header(run_dir / facts.filename, facts.kind)
        assert header.config_sha256 == section_hash(config, facts.name)
        assert staleness(config, run_dir, header) is None
    moved = config.with_overrides({"cost.band": 0.5})
    assert section_hash(moved, "optimize") != section_hash(config, "optimize")   # the fast path misses...
    header = read_header(run_dir / STAGE["optimize"].filename, "nominal")
    assert staleness(moved, run_dir, header) is None                             # ...the recorded settings agree


def test_a_band_override_through_the_api_is_scoring_only(tiny_run):
    cfg, run_dir = tiny_run
    moved = load_config(cfg).with_overrides({"cost.band": None})   # no band at all
    for facts in STAGES:
        why = staleness(moved, run_dir, read_header(run_dir / facts.filename, facts.kind))
        assert (why is None) is (not facts.scores), (facts.name, why)


def test_a_new_band_is_judged_against_the_nominal_afresh(tiny_run):
    """optimize's miss-the-band warning follows the band in force when evaluate reruns alone:
    a band far wider than the field gives none; one half the nominal's own worst deviation over
    the hold (computed here from nominal.h5's x, heat1d's target 150 F, dt 0.25 s, hold from
    2 s) gives the warning."""
    cfg, run_dir = tiny_run
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["nominal_misses_band"] is None and summary["warnings"] == []
    with h5py.File(run_dir / "nominal.h5") as fh:
        x = fh["x"][()]
    k = np.arange(x.shape[0])
    hold = (k >= 1) & (k * 0.25 >= 2.0)
    deviation = float(np.abs(x[hold] - 150.0).max())
    set_cost(cfg, band=deviation / 2)
    result = invoke("run", "--config", cfg, "--run-dir", run_dir, "--quiet")
    assert result.exit_code == 0, result.output
    summary = json.loads((run_dir / "summary.json").read_text())
    miss = summary["nominal_misses_band"]
    assert miss is not None and miss["band"] == deviation / 2
    assert miss["max_deviation"] == pytest.approx(deviation, rel=1e-12)
    assert any("misses the band" in w for w in summary["warnings"])


def test_a_guard_key_makes_nothing_stale(tiny_run):
    """evaluate.oracle_max_states only refuses work before it starts (facts.GUARDS): an artifact
    made under another limit (e.g. the old default 500) stays fresh, files byte-identical."""
    cfg, run_dir = tiny_run
    before = digests(run_dir)
    evaluation = hashlib.sha256((run_dir / "evaluation.h5").read_bytes()).hexdigest()
    data = yaml.safe_load(cfg.read_text())
    data["evaluate"]["oracle_max_states"] = 500
    write_yaml(cfg, data)
    result = invoke("run", "--config", cfg, "--run-dir", run_dir, "--quiet")
    assert result.exit_code == 0, result.output
    assert digests(run_dir) == before
    assert hashlib.sha256((run_dir / "evaluation.h5").read_bytes()).hexdigest() == evaluation
