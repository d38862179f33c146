"""heat3d end to end: configs/heat3d_20.yaml through `soc run` in CI size (a shorter horizon,
fewer parameters, lags and runs), and the 3-D report figures (soc_cli/report/fig_slices.py)
read back against the run's own evaluation.h5."""

import json

import numpy as np
import pytest
import yaml

from soc_cli.artifacts import read_artifact
from soc_cli.report.fig_slices import worst_point
from soc_cli.report.load import load_run
from soc_cli.report.render import FIGURES
from tests.clirun import invoke, stderr_of, write_yaml

# The config's physics and noise; the horizon still reaches 7.5 s into the hold window (37.5 s).
# ~11 s of CPU in all (a 2-core machine shared by six processes: 35 s of wall time).
SMOKE = {"horizon": {"steps": 90}, "optimize": {"knot_spacing": 30, "ensemble_size": 10},
         "identify": {"p": 4, "q": 4}, "evaluate": {"runs": 20}}


@pytest.fixture(scope="module")
def heat3d_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("heat3d")
    cfg = yaml.safe_load(open("configs/heat3d_20.yaml"))
    for section, values in SMOKE.items():
        cfg[section].update(values)
    path = write_yaml(tmp / "heat3d_smoke.yaml", cfg)
    result = invoke("run", "--config", path, "--run-dir", tmp / "run", "--quiet")
    assert result.exit_code == 0, stderr_of(result)
    return tmp / "run"


def test_closed_loop_beats_open_loop_on_the_cube(heat3d_run):
    summary = json.loads((heat3d_run / "summary.json").read_text())
    closed, open_ = summary["controllers"]["closed_loop"], summary["controllers"]["open_loop"]
    # The expected cost includes the nominal's own (~127 of it here), which feedback cannot remove;
    # the rms error and the band are where the noise shows (measured 0.60 vs 1.25, 60 % vs 10 %).
    assert closed["expected_cost"] < open_["expected_cost"]
    assert closed["rms_error"] < 0.7 * open_["rms_error"]
    assert closed["in_band_fraction"] >= open_["in_band_fraction"] + 0.3


def test_the_report_draws_slices_and_no_plate_maps(heat3d_run):
    figures = {p.stem for p in (heat3d_run / "figures").glob("*.png")}
    assert {"slices_mean", "slices_deviation"} <= figures
    assert not {name for name in figures if name.startswith("field_")}
    assert "figures/slices_deviation.png" in (heat3d_run / "report.md").read_text()


def _hold_mean(run_dir):
    ev = read_artifact(run_dir / "evaluation.h5", "evaluation").data
    t = np.asarray(ev["time"])
    hold = np.flatnonzero(t >= 37.5 - 1e-9)
    assert hold.size == 16
    return np.asarray(ev["closed_loop"]["state_mean"]), np.asarray(ev["target"]), hold


def test_the_worst_point_is_the_largest_deviation_in_the_hold_window(heat3d_run):
    mean, target, hold = _hold_mean(heat3d_run)
    dev = mean[hold] - target
    k_h, i = np.unravel_index(np.argmax(np.abs(dev)), dev.shape)
    assert worst_point(load_run(heat3d_run), "closed_loop") == (hold[k_h], i, dev[k_h, i])


@pytest.mark.parametrize("name", ["slices_mean", "slices_deviation"])
def test_slices_are_the_mid_planes_and_the_planes_through_the_worst_point(heat3d_run, name):
    mean, target, _ = _hold_mean(heat3d_run)
    run = load_run(heat3d_run)
    k, i, _ = worst_point(run, "closed_loop")
    field = (mean[k] - target if name == "slices_deviation" else mean[k]).reshape(20, 20, 20)   # [z, y, x]
    l, j, m = np.unravel_index(i, (20, 20, 20))
    fig, caption = FIGURES[name](run)
    maps = [ax for ax in fig.axes if ax.images]
    expected = [field[:, :, 10], field[:, 10, :], field[10], field[:, :, m], field[:, j, :], field[l]]
    for ax, want in zip(maps, expected, strict=True):
        np.testing.assert_array_equal(ax.images[0].get_array(), want)
        assert ax.images[0].origin == "lower"
    L = 0.6
    assert [ax.get_title().split(" (")[0] for ax in maps] == [
        f"x = {10 * L / 20:.3g} m", f"y = {10 * L / 19:.3g} m", f"z = {10 * L / 19:.3g} m",
        f"x = {m * L / 20:.3g} m", f"y = {j * L / 19:.3g} m", f"z = {l * L / 19:.3g} m"]
    assert [(ax.get_xlabel(), ax.get_ylabel()) for ax in maps[:3]] == [("y [m]", "z [m]"), ("x [m]", "z [m]"),
                                                                      ("x [m]", "y [m]")]
    np.testing.assert_allclose(maps[0].images[0].get_extent(), [-L / 38, L + L / 38, -L / 38, L + L / 38])
    assert f"t = {run.time[k]:g} s" in caption
