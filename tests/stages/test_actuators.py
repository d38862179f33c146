"""Saturating actuators through the stages and the CLI: the saturation bookkeeping, mpc and
replan on the smoke task, and their bad inputs."""

import json

import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from soc_cli import load_config
from soc_cli.artifacts import load_artifact
from soc_cli.cli import cli
from soc_cli.stages import evaluate, run_pipeline

SMOKE = "configs/heat1d_smoke.yaml"


@pytest.fixture(scope="module")
def actuated(tmp_path_factory):
    """The smoke task with performance outputs, evaluated with saturation on and off."""
    run_dir = tmp_path_factory.mktemp("actuated")
    cfg = load_config(SMOKE).with_overrides({
        "identify.performance_outputs": {"kind": "pod", "modes": 6},
        "evaluate.controllers": ["closed_loop", "mpc", "replan", "open_loop"],
        "evaluate.runs": 100, "evaluate.figures": False,
        "evaluate.replan": {"trigger": "innovation", "threshold": 0.05, "min_gap": 5},
    })
    run_pipeline(cfg, run_dir)
    clipped = json.loads((run_dir / "summary.json").read_text())
    clipped_ev = load_artifact(run_dir / "evaluation.h5")
    free = cfg.with_overrides({"evaluate.saturate": False})
    evaluate.run(free, run_dir, force=True)
    return cfg, clipped, clipped_ev, json.loads((run_dir / "summary.json").read_text()), load_artifact(
        run_dir / "evaluation.h5")


def test_saturation_is_on_where_the_task_has_bounds(actuated):
    cfg, clipped, ev, free, free_ev = actuated
    assert clipped["saturate"] is True and free["saturate"] is False
    c = clipped["controllers"]
    assert 0.0 < c["closed_loop"]["saturated_fraction"] < 1.0
    assert c["open_loop"]["saturated_fraction"] == 0.0            # the nominal is within its bounds
    # The per-step shares in evaluation.h5 average to the summary's fraction.
    assert np.asarray(ev["closed_loop"]["saturated"]).mean() == pytest.approx(c["closed_loop"]["saturated_fraction"])
    # The applied command stays within [0, 20] for every run: its mean does, and mpc never clips.
    for name in ("closed_loop", "mpc", "replan"):
        u = np.asarray(ev[name]["control_mean"])
        assert u.min() >= 0.0 and u.max() <= 20.0
    assert c["mpc"]["saturated_fraction"] == 0.0 and c["mpc"]["first_move_on_bound_fraction"] > 0
    assert all(m["saturated_fraction"] == 0.0 for m in free["controllers"].values())


def test_mpc_without_active_bounds_is_the_lqg(actuated):
    _, _, _, free, free_ev = actuated
    np.testing.assert_allclose(np.asarray(free_ev["mpc"]["cost"]), np.asarray(free_ev["closed_loop"]["cost"]),
                               rtol=1e-9)
    assert free["controllers"]["mpc"]["qp_constrained_fraction"] == 0.0


def test_saturation_costs_the_lqg_and_mpc_recovers_some(actuated):
    _, clipped, _, free, _ = actuated
    c, f = clipped["controllers"], free["controllers"]
    assert c["closed_loop"]["expected_cost"] > f["closed_loop"]["expected_cost"]
    assert c["mpc"]["expected_cost"] < c["closed_loop"]["expected_cost"]


def test_replan_reports_its_replans(actuated):
    _, clipped, _, _, _ = actuated
    r = clipped["controllers"]["replan"]
    assert r["replans_mean"] > 0 and r["replan_model_steps"] > 0 and r["replan_seconds"] >= 0
    assert np.isfinite(r["expected_cost"])


def _write(tmp_path, **changes):
    data = yaml.safe_load(open(SMOKE))
    for dotted, value in changes.items():
        section, key = dotted.split("__")
        data.setdefault(section, {})[key] = value
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.parametrize("changes, needle", [
    ({"evaluate__controllers": ["replan"]}, "replan replans from an estimate of the whole field"),
    ({"evaluate__saturate": True, "cost__u_lower": None, "cost__u_upper": None}, "evaluate.saturate"),
    ({"evaluate__mpc": {"horizon": 0}}, "evaluate.mpc.horizon"),
    ({"evaluate__replan": {"trigger": "sometimes"}}, "evaluate.replan.trigger"),
    ({"identify__performance_outputs": {"kind": "pod", "modes": 0}}, "identify.performance_outputs.modes"),
])
def test_bad_actuator_settings_are_one_line_and_exit_2(tmp_path, changes, needle):
    path = _write(tmp_path, **changes)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    result = CliRunner().invoke(cli, ["run", "--config", str(path), "--run-dir", str(run_dir), "--quiet"])
    assert result.exit_code == 2, result.output
    assert needle in result.output and "Traceback" not in result.output
    assert not any(run_dir.iterdir())                       # refused before anything was written
