"""optimize's check of the planned nominal against the task's band (issue 17 §1.1), the cost's
four parts in evaluate, and the per-step in-band share."""

import json

import h5py
import numpy as np
import pytest

from soc_cli.numerics.cost import TaskCost
from soc_cli.stages.optimize import COST_PARTS, nominal_check
from tests.clirun import invoke, stderr_of, write_yaml

SMALL_FIELD = {"factory": "tests.plugins.report_models:small_field"}


def _config(tmp_path, name="sf", cost=None, noise=None, runs=100):
    data = {
        "model": SMALL_FIELD,
        "horizon": {"steps": 60},
        "noise": noise or {"process_cov": 1.0e-4, "measurement_cov": 1.0e-6, "initial_cov": 0.0},
        "optimize": {"max_iter": 30, "ensemble_size": 10},
        "identify": {"p": 5, "q": 5},
        "evaluate": {"runs": runs, "controllers": ["closed_loop", "open_loop"], "figures": False},
    }
    if cost is not None:
        data["cost"] = cost
    return write_yaml(tmp_path / f"{name}.yaml", data)


def _attrs(path):
    with h5py.File(path, "r") as fh:
        return dict(fh.attrs)


@pytest.fixture(scope="module")
def small_field_run(tmp_path_factory):
    """A field of ~0.1 driven by commands of ~1 under the generic control weight 0.001."""
    tmp = tmp_path_factory.mktemp("small_field")
    run_dir = tmp / "run"
    result = invoke("run", "--config", _config(tmp), "--run-dir", run_dir)
    assert result.exit_code == 0, result.output
    return run_dir, result


def test_a_nominal_that_misses_the_band_is_a_warning_that_names_the_weight(small_field_run):
    run_dir, result = small_field_run
    err = stderr_of(result)
    lines = [line for line in err.splitlines() if "warning" in line]
    assert len(lines) == 1, err
    line = lines[0]
    assert line.startswith("soc optimize: warning: the planned nominal misses the band ± 0.003")
    assert "the control weight dominates (cost.control_weight = 0.001)" in line
    assert "try cost.control_weight: 1e-05" in line
    attrs = _attrs(run_dir / "nominal.h5")
    assert json.loads(attrs["warnings"]) == [line.split("warning: ", 1)[1]]
    check = json.loads(attrs["nominal_check"])
    with h5py.File(run_dir / "nominal.h5", "r") as fh:
        x = fh["x"][()]
    hold = np.arange(61) * 0.1 >= 2.0 - 1e-9
    assert check["max_deviation"] == pytest.approx(np.abs(x[hold] - 0.1).max(), rel=1e-12)
    assert check["miss"] == pytest.approx(check["max_deviation"] - 0.003, rel=1e-12)


def test_the_warning_is_carried_into_summary_json(small_field_run):
    run_dir, result = small_field_run
    summary = json.loads((run_dir / "summary.json").read_text())
    assert len(summary["warnings"]) == 1 and "misses the band" in summary["warnings"][0]
    miss = summary["nominal_misses_band"]
    assert miss["band"] == 0.003 and miss["miss"] > 0.03 and miss["control_weight"] == 0.001
    assert 0 < miss["suggested_control_weight"] < 1e-4
    assert "warning: the planned nominal misses the band" in result.output     # evaluate's summary line


def test_the_suggested_weight_brings_the_nominal_inside_the_band(small_field_run, tmp_path):
    run_dir, _ = small_field_run
    suggested = json.loads((run_dir / "summary.json").read_text())["nominal_misses_band"]["suggested_control_weight"]
    result = invoke("optimize", "--config", _config(tmp_path, "fixed", cost={"control_weight": suggested}),
                    "--run-dir", tmp_path / "fixed")
    assert result.exit_code == 0, result.output
    assert "warning" not in stderr_of(result)
    check = json.loads(_attrs(tmp_path / "fixed" / "nominal.h5")["nominal_check"])
    assert check["max_deviation"] < 0.003 and json.loads(_attrs(tmp_path / "fixed" / "nominal.h5")["warnings"]) == []


def test_the_paper_nominal_shows_no_warning(tmp_path):
    result = invoke("optimize", "--config", "configs/heat1d_paper.yaml", "--run-dir", tmp_path)
    assert result.exit_code == 0, result.output
    assert "warning" not in stderr_of(result)
    attrs = _attrs(tmp_path / "nominal.h5")
    assert json.loads(attrs["warnings"]) == []
    check = json.loads(attrs["nominal_check"])
    assert check["max_deviation"] < check["band"] == 3.0


def test_cost_parts_of_the_runs(small_field_run):
    """Every run's four parts sum to its cost; their means are summary.json's cost_parts."""
    run_dir, _ = small_field_run
    summary = json.loads((run_dir / "summary.json").read_text())
    with h5py.File(run_dir / "evaluation.h5", "r") as fh:
        assert json.loads(fh.attrs["cost_parts"]) == list(COST_PARTS)
        for name in ("closed_loop", "open_loop"):
            parts, cost = fh[name]["cost_parts"][()], fh[name]["cost"][()]
            assert parts.shape == (100, 4) and (parts >= 0).all()
            np.testing.assert_allclose(parts.sum(axis=1), cost, rtol=1e-12)
            means = summary["controllers"][name]["cost_parts"]
            np.testing.assert_allclose([means[p] for p in COST_PARTS], parts.mean(axis=0), rtol=1e-12)


def test_noise_free_runs_have_the_nominals_parts_and_in_band_share(tmp_path):
    """W = 0 and no initial spread: every open-loop run is the nominal, so its cost parts are the
    nominal's (written out here from x and u), and the in-band share at step k is 1 where the
    nominal is in the band and 0 where it is not."""
    cfg = _config(tmp_path, noise={"process_cov": 0.0, "measurement_cov": 1.0e-6, "initial_cov": 0.0},
                  cost={"band": 0.03}, runs=50)
    result = invoke("run", "--config", cfg, "--run-dir", tmp_path / "run")
    assert result.exit_code == 0, result.output
    with h5py.File(tmp_path / "run" / "nominal.h5", "r") as fh:
        x, u = fh["x"][()], fh["u"][()]
    with h5py.File(tmp_path / "run" / "evaluation.h5", "r") as fh:
        parts, share = fh["open_loop"]["cost_parts"][()], fh["open_loop"]["in_band_share"][()]
    t = np.arange(61) * 0.1
    hold = t >= 2.0 - 1e-9
    state = np.mean((x - 0.1) ** 2, axis=1)              # weights 1 before and in the hold
    control = 1e-3 * np.sum(u**2, axis=1)
    expected = [state[1:][~hold[1:]].sum(), state[1:][hold[1:]].sum(), control[~hold[:-1]].sum(),
                control[hold[:-1]].sum()]
    np.testing.assert_allclose(parts, np.tile(expected, (50, 1)), rtol=1e-10)
    inside = np.all(np.abs(x - 0.1) <= 0.03, axis=1)
    assert inside.any() and not inside.all()
    np.testing.assert_array_equal(share, inside.astype(float))


def test_in_band_share_bounds_the_success_rate(small_field_run, tmp_path):
    """A run that meets the task is in the band at every hold step, so the share in the band
    at any hold step is at least the share of runs that met the task."""
    cfg = _config(tmp_path, cost={"band": 0.05, "control_weight": 1.0e-5})
    result = invoke("run", "--config", cfg, "--run-dir", tmp_path / "run")
    assert result.exit_code == 0, result.output
    with h5py.File(tmp_path / "run" / "evaluation.h5", "r") as fh:
        for name in ("closed_loop", "open_loop"):
            share, met = fh[name]["in_band_share"][()], fh[name]["in_band"][()]
            hold = np.arange(61) * 0.1 >= 2.0 - 1e-9
            assert share.shape == (61,)
            assert share[hold].min() >= met.mean()


def _scalar_cost(c, band, target=1.0):
    return TaskCost.build(target=np.array([target]), N=1, dt=1.0, hold_start=0.0, transient_weight=1.0,
                          hold_weight=1.0, control_weight=c, covariance_weight=0.0, band=band, u_lower=None,
                          u_upper=None)


@pytest.mark.parametrize("g, c", [(0.1, 1e-3), (2.0, 0.5), (0.3, 0.3)])
def test_suggested_weight_is_exact_on_the_scalar_model(g, c):
    """One step x_1 = g u_0 aiming at D = 1: the optimum u = g D / (g^2 + c) falls short by
    D c / (g^2 + c). The suggested weight c' puts that shortfall at a quarter of the band."""
    band = 0.02
    u = np.array([[g / (g * g + c)]])
    x = np.array([[0.0], [g * u[0, 0]]])
    check = nominal_check(_scalar_cost(c, band), x, u, 1.0)
    assert check["max_deviation"] == pytest.approx(c / (g * g + c), rel=1e-12)
    assert check["hold_state_share"] == pytest.approx(c / (g * g + c), rel=1e-12)
    c_new = check["suggested_control_weight"]
    assert c_new / (g * g + c_new) == pytest.approx(0.25 * band, rel=1e-9)


def test_the_band_test_is_all_abs_within_exactly():
    """The Monte Carlo's band test is all(|x - target| <= band) exactly: on the band's edges, one
    ulp either side of them, and NaN (outside)."""
    from soc_cli.numerics.simulation.montecarlo import _in_band

    target = np.array([150.0, -2.0, 0.0])
    band = 3.0
    edges = [target + band, target - band, np.nextafter(target + band, np.inf), np.nextafter(target - band, -np.inf),
             np.nextafter(target + band, -np.inf), target]
    rng = np.random.default_rng(0)
    x = np.stack([e.copy() for e in edges] + list(target + rng.uniform(-3.2, 3.2, (200, 3))))
    x[7, 1] = np.nan
    np.testing.assert_array_equal(_in_band(x, target, band), np.all(np.abs(x - target) <= band, axis=1))
