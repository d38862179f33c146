"""End to end on the smoke config: every stage through the CLI, artifacts valid and fresh."""

import numpy as np
import pytest
from click.testing import CliRunner

from soc_cli.artifacts import read_artifact
from soc_cli.cli import cli
from soc_cli.config import load_config
from soc_cli.numerics.linear import rom_markov

SMOKE = "configs/heat1d_smoke.yaml"


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("smoke")
    runner = CliRunner()
    result = runner.invoke(cli, ["run", "--config", SMOKE, "--run-dir", str(run_dir), "--quiet"])
    assert result.exit_code == 0, result.output
    return run_dir, result


def test_run_writes_every_artifact(smoke_run):
    run_dir, result = smoke_run
    for name in ("nominal.h5", "rom.h5", "gains.h5"):
        assert (run_dir / name).is_file(), result.output


def test_nominal_reaches_the_band(smoke_run):
    """The optimized belief mean holds the smoke task's band (150 +/- 3 F) over its hold window."""
    run_dir, _ = smoke_run
    nominal = read_artifact(run_dir / "nominal.h5", "nominal")
    dt = nominal.attrs["dt"]
    hold = np.arange(nominal["belief_mean"].shape[0]) * dt >= load_config(SMOKE).cost.hold_start - 1e-9
    assert np.abs(nominal["belief_mean"][hold] - 150.0).max() < 3.0
    assert nominal.attrs["cost"] < nominal["cost_history"][0] / 10


def test_rom_reproduces_its_experiments(smoke_run):
    """TV-ERA's ROM must reproduce the experiments' Markov parameters, edges included."""
    run_dir, _ = smoke_run
    rom = read_artifact(run_dir / "rom.h5", "rom")
    N = rom["A"].shape[0]
    h_rom = rom_markov(rom["A"], rom["B"], rom["C"])
    h_exp = rom["markov"]
    err = np.linalg.norm(h_rom - h_exp) / np.linalg.norm(h_exp)
    assert err == pytest.approx(rom.attrs["markov_rel_error"], rel=1e-9)
    assert err < 1e-3
    # The last time step (k = N) is reproduced as well as the middle.
    edge = np.linalg.norm(h_rom[N] - h_exp[N]) / np.linalg.norm(h_exp[N])
    assert edge < 1e-3


def test_second_run_skips_fresh_stages(smoke_run):
    run_dir, _ = smoke_run
    before = {p.name: p.stat().st_mtime_ns for p in run_dir.glob("*.h5")}
    result = CliRunner().invoke(cli, ["run", "--config", SMOKE, "--run-dir", str(run_dir), "--quiet"])
    assert result.exit_code == 0, result.output
    assert result.output.count("fresh, skipped") == len(before)
    assert before == {p.name: p.stat().st_mtime_ns for p in run_dir.glob("*.h5")}


@pytest.mark.parametrize(
    "section, key, value, rerun",
    [
        ("evaluate", "runs", 100, ["evaluate"]),
        ("design", "control_weight", 0.02, ["design", "evaluate"]),
        ("identify", "p", 5, ["identify", "design", "evaluate"]),
        ("optimize", "max_iter", 3, ["optimize", "identify", "design", "evaluate"]),
    ],
)
def test_run_reruns_exactly_the_stale_stages(smoke_run, tmp_path, section, key, value, rerun):
    import shutil

    import yaml

    run_dir, _ = smoke_run
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    data = yaml.safe_load(open(SMOKE))
    data.setdefault(section, {})[key] = value
    cfg = tmp_path / "changed.yaml"
    cfg.write_text(yaml.safe_dump(data))
    result = CliRunner().invoke(cli, ["run", "--config", str(cfg), "--run-dir", str(copy), "--quiet"])
    assert result.exit_code == 0, result.output
    ran = [line.split(":")[0] for line in result.output.splitlines() if line and not line.startswith(" ")
           and "fresh, skipped" not in line]
    assert ran == rerun, result.output


def test_each_stage_records_its_model_time_within_its_wall_time(smoke_run):
    """model_time_s (seconds inside the model's step and observe) is in every stage's attributes
    and in summary.json beside timing_s: positive for the stages that step the model, zero for
    design (it never calls the model), and never more than the stage's wall time in-process."""
    import json

    run_dir, _ = smoke_run
    summary = json.loads((run_dir / "summary.json").read_text())
    model_time, wall = summary["model_time_s"], summary["timing_s"]
    assert set(model_time) == {"optimize", "identify", "design", "evaluate"}
    for stage, kind, filename in (("optimize", "nominal", "nominal.h5"), ("identify", "rom", "rom.h5"),
                                  ("design", "gains", "gains.h5"), ("evaluate", "evaluation", "evaluation.h5")):
        attrs = read_artifact(run_dir / filename, kind).attrs
        assert attrs["model_time_s"] == model_time[stage]
        assert 0.0 <= model_time[stage] <= wall[stage] == attrs["wall_time_s"]
        if stage != "design":
            assert model_time[stage] > 0.0
    assert model_time["design"] == 0.0
