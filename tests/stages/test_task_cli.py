"""The general task through the command line (issue 19): performance outputs identified from the
same experiments, the design from the task, regions, output bounds held by mpc, bad inputs."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
import yaml

from tests.clirun import invoke, stderr_of, write_yaml

CHAIN = "tests.plugins.performance:make"


def _chain_config(tmp_path, cost, controllers=("closed_loop", "open_loop", "oracle"), **extra):
    data = {
        "model": {"factory": CHAIN},
        "horizon": {"steps": 30},
        "noise": {"process_cov": 0.01, "measurement_cov": 0.01, "initial_cov": 0.0},
        "cost": cost,
        "optimize": {"max_iter": 5, "ensemble_size": 8},
        "identify": {"p": 10, "q": 10},
        "evaluate": {"runs": 100, "controllers": list(controllers), "figures": False},
        **extra,
    }
    return write_yaml(tmp_path / "task.yaml", data)


def test_performance_outputs_markov_parameters_direct_term_and_the_oracle(tmp_path):
    """z = C1 x + D12 u: identify measures z's Markov parameters C1 A^(k-j-1) B and D_z = D12 from
    the experiments; ROM-LQG designed from the task (Q, R, cross term) matches the oracle."""
    cfg = _chain_config(tmp_path, {"performance_weight": 1.0, "performance_target": 0.5, "control_weight": 0.01})
    res = invoke("run", "--config", cfg, "--run-dir", tmp_path / "run", "--quiet")
    assert res.exit_code == 0, stderr_of(res)
    from tests.plugins.performance import PerformanceChain

    m = PerformanceChain()
    with h5py.File(tmp_path / "run" / "rom.h5") as f:
        mz, D_z, C_z = f["markov_z"][()], f["D_z"][()], f["C_z"][()]
        assert f.attrs["performance_outputs"] == "model"
    for k, j in [(1, 0), (5, 2), (20, 3)]:
        exact = m.C1 @ np.linalg.matrix_power(m.A, k - j - 1) @ m.B
        np.testing.assert_allclose(mz[k, j], exact, atol=1e-9)
    np.testing.assert_allclose(D_z, np.broadcast_to(m.D12, D_z.shape), atol=1e-10)
    assert C_z.shape[1] == 3
    s = json.loads((tmp_path / "run" / "summary.json").read_text())["controllers"]
    assert s["closed_loop"]["expected_cost"] == pytest.approx(s["oracle"]["expected_cost"], rel=2e-3)
    assert s["closed_loop"]["tracking_rms_error"] < s["open_loop"]["tracking_rms_error"]


def test_a_region_weighs_its_states_and_the_band_is_the_regions(tmp_path):
    cfg = _chain_config(tmp_path, {"state_weight": "front", "band": 0.05, "target": 1.5},
                        identify={"p": 10, "q": 10, "performance_outputs": {"kind": "pod", "modes": 6}})
    res = invoke("run", "--config", cfg, "--run-dir", tmp_path / "run", "--quiet")
    assert res.exit_code == 0, stderr_of(res)
    from soc_cli import build_model, load_config
    from soc_cli.numerics.control.weights import pod_state_weight, rom_state_weights
    from soc_cli.stages.problem import build_problem

    c = load_config(cfg)
    p = build_problem(c, build_model(c.model, base_dir=c.base_dir))
    # the region's weights scaled to mean 1: the state term is the region's mean square
    np.testing.assert_array_equal(p.cost.state_weight, np.r_[np.full(4, 2.0), np.zeros(4)])
    with h5py.File(tmp_path / "run" / "rom.h5") as f, h5py.File(tmp_path / "run" / "gains.h5") as g:
        U, C_z, C = f["pod_basis"][()], f["C_z"][()], f["C"][()]
        G = U.T @ np.diag(p.cost.state_weight) @ U
        expect = rom_state_weights(C, p.Q_y, p.Q_f, p.cost.weights, c.design.weight_schedule, C_z, 8, G)
        np.testing.assert_allclose(g["Q"][()], expect, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(pod_state_weight(U, p.cost.state_weight), G)
    # the report says what the band checks: the region's states, not the whole field
    assert invoke("report", str(tmp_path / "run")).exit_code == 0
    report = (tmp_path / "run" / "report.md").read_text()
    assert "every state of the region 'front' within target ± 0.05" in report
    assert "whole field" not in report and "bring every state to" not in report


def test_output_bounds_held_by_mpc_through_the_cli(tmp_path):
    """configs/heat1d_output_bound.yaml at 200 runs: mpc's violation fraction <= 1 %, ROM-LQG's above."""
    from soc_cli import load_config

    cfg = load_config("configs/heat1d_output_bound.yaml").with_overrides({"evaluate.runs": 200,
                                                                         "evaluate.figures": False})
    path = write_yaml(tmp_path / "ob.yaml", cfg.resolved())
    res = invoke("run", "--config", path, "--run-dir", tmp_path / "run", "--quiet")
    assert res.exit_code == 0, stderr_of(res)
    s = json.loads((tmp_path / "run" / "summary.json").read_text())["controllers"]
    assert s["mpc"]["constraint_violation_fraction"] <= 0.01
    assert s["closed_loop"]["constraint_violation_fraction"] > 0.03
    assert s["mpc"]["qp_unconverged"] == 0


@pytest.mark.parametrize("cost, needle", [
    ({"state_weight": "nowhere"}, "cost.state_weight: no region 'nowhere'; the model offers: front, tail"),
    ({"state_weight": [1.0, 2.0]}, "cost.state_weight: expected a scalar or a list of 8"),
    ({"performance_target": [[0.0, 1.0]]}, "cost.performance_target: a time table needs rows [t, z_1..z_3]"),
    ({"performance_target": "missing.csv"}, "cost.performance_target: file 'missing.csv' not found"),
    ({"performance_lower": 2.0, "performance_upper": 1.0}, "cost.performance_lower: must not exceed"),
    ({"control_weight": [[1.0, 2.0], [0.0, 1.0]]}, "cost.control_weight: the matrix must be symmetric"),
])
def test_bad_task_values_are_one_line_naming_the_key(tmp_path, cost, needle):
    cfg = _chain_config(tmp_path, cost)
    res = invoke("optimize", "--config", cfg, "--run-dir", tmp_path / "run")
    assert res.exit_code == 2
    err = stderr_of(res)
    assert needle in err and "Traceback" not in err and err.count("\n") == 1


def test_performance_keys_on_a_model_without_performance_outputs(tmp_path):
    cfg = write_yaml(tmp_path / "c.yaml", {"model": {"factory": "tests.plugins.linear:LinearChain"},
                                           "horizon": {"steps": 10}, "cost": {"performance_weight": 1.0}})
    res = invoke("optimize", "--config", cfg, "--run-dir", tmp_path / "run")
    assert res.exit_code == 2
    assert "cost.performance_weight: the model has no performance outputs" in stderr_of(res)


def test_performance_target_from_a_csv_table_beside_the_config(tmp_path):
    from soc_cli import build_model, load_config
    from soc_cli.stages.problem import build_problem

    (tmp_path / "ref.csv").write_text("0.0, 1, 2, 3\n1.0, 3, 2, 1\n")
    cfg = load_config(_chain_config(tmp_path, {"performance_weight": 1.0, "performance_target": "ref.csv"}))
    p = build_problem(cfg, build_model(cfg.model, base_dir=cfg.base_dir))
    t = np.arange(30) * 0.1
    np.testing.assert_allclose(p.cost.performance.target[:, 0], np.interp(t, [0, 1], [1, 3]))
    np.testing.assert_allclose(p.cost.performance.target[:, 2], np.interp(t, [0, 1], [3, 1]))
    assert p.cost.weights.max() == 0.0      # the task is on z alone: state weight 0


def test_an_edit_to_the_reference_file_makes_the_task_stages_stale_naming_it(tmp_path):
    """cost.performance_target naming a CSV beside the config: its sha256 is in the provenance of
    the stages the cost feeds (nominal.h5, evaluation.h5), not in the others'; editing it makes
    the chain stale naming the file; deleting it is one line, exit 2."""
    import hashlib

    ref = tmp_path / "ref.csv"
    ref.write_text("0.0, 1, 2, 3\n1.0, 3, 2, 1\n")
    cfg = _chain_config(tmp_path, {"performance_weight": 1.0, "performance_target": "ref.csv"},
                        controllers=("closed_loop",))
    run = tmp_path / "run"
    res = invoke("run", "--config", cfg, "--run-dir", run, "--quiet")
    assert res.exit_code == 0, stderr_of(res)
    sha = hashlib.sha256(ref.read_bytes()).hexdigest()
    for name, recorded in [("nominal.h5", True), ("rom.h5", False), ("gains.h5", False), ("evaluation.h5", True)]:
        with h5py.File(run / name) as f:
            assert ("files_sha256" in f.attrs) == recorded, name
            if recorded:
                assert json.loads(f.attrs["files_sha256"]) == {"cost": {"ref.csv": sha}}
    # unchanged: every stage is fresh (evaluate reruns without complaint)
    res = invoke("evaluate", "--config", cfg, "--run-dir", run, "--quiet")
    assert res.exit_code == 0, stderr_of(res)
    ref.write_text("0.0, 1, 2, 3\n1.0, 3, 2, 1.5\n")
    for stage in ("identify", "evaluate"):
        res = invoke(stage, "--config", cfg, "--run-dir", run, "--quiet")
        assert res.exit_code == 2, stage
        err = stderr_of(res)
        assert "nominal.h5: stale — file ref.csv (cost.performance_target) changed since it was made" in err
        assert "rerun `soc optimize`" in err and err.count("\n") == 1 and "Traceback" not in err
    ref.unlink()
    res = invoke("evaluate", "--config", cfg, "--run-dir", run, "--quiet")
    assert res.exit_code == 2
    err = stderr_of(res)
    assert "cost.performance_target: file 'ref.csv' not found" in err and err.count("\n") == 1


def test_mpc_takes_the_cross_term_of_a_task_on_performance_outputs(tmp_path):
    """z = C1 x + D12 u weighed (the design has a cross term M and per-step R): mpc is no longer
    refused; without bounds and with the horizon the whole run its moves are the LQR's, so every
    run's cost is ROM-LQG's."""
    cfg = _chain_config(tmp_path, {"performance_weight": 1.0, "performance_target": 0.5, "control_weight": 0.01},
                        controllers=("closed_loop", "mpc"))
    data = yaml.safe_load(cfg.read_text())
    data["evaluate"]["mpc"] = {"horizon": 30, "tol": 1e-12}
    write_yaml(cfg, data)
    res = invoke("run", "--config", cfg, "--run-dir", tmp_path / "run", "--quiet")
    assert res.exit_code == 0, stderr_of(res)
    with h5py.File(tmp_path / "run" / "gains.h5") as g:
        assert "M" in g and "L_u" not in g
    with h5py.File(tmp_path / "run" / "evaluation.h5") as f:
        lqg, mpc = f["closed_loop/cost"][()], f["mpc/cost"][()]
    np.testing.assert_allclose(mpc, lqg, rtol=1e-9)


def test_the_rate_weight_through_the_cli(tmp_path):
    """cost.rate_weight: gains.h5 holds the gains on the move applied last; ROM-LQG (which feeds
    back the applied move) is within 1 % of the full-order oracle (rate-aware as well), mpc
    without bounds over the whole run is ROM-LQG run by run, and the same LQR designed without
    the rate weight, on the same noise, costs more and moves the inputs more."""
    from soc_cli import build_model, load_config
    from soc_cli.artifacts import read_artifact
    from soc_cli.numerics.control.controllers import LQGController
    from soc_cli.numerics.control.lqg import lqr_gains
    from soc_cli.numerics.simulation.montecarlo import RunPlan, simulate
    from soc_cli.stages.linear import gains_from, noise_of, nominal_from, rom_from
    from soc_cli.stages.problem import build_problem

    path = _chain_config(tmp_path, {"rate_weight": [[2.0, 0.5], [0.5, 1.0]], "control_weight": 0.01},
                         controllers=("closed_loop", "oracle", "mpc"))
    data = yaml.safe_load(path.read_text())
    data["evaluate"]["mpc"] = {"horizon": 30, "tol": 1e-12}
    data["noise"]["process_cov"] = 0.1
    write_yaml(path, data)
    run = tmp_path / "run"
    res = invoke("run", "--config", path, "--run-dir", run, "--quiet")
    assert res.exit_code == 0, stderr_of(res)
    with h5py.File(run / "gains.h5") as g:
        assert g["L_u"].shape == (30, 2, 2) and g["S_u"].shape[1:] == (g["L"].shape[2] + 2, 2)
        assert np.all(g["L_u"][0] == 0.0) and np.abs(g["L_u"][5]).max() > 0
    s = json.loads((run / "summary.json").read_text())["controllers"]
    assert s["closed_loop"]["expected_cost"] == pytest.approx(s["oracle"]["expected_cost"], rel=1e-2)
    with h5py.File(run / "evaluation.h5") as f:
        np.testing.assert_allclose(f["mpc/cost"][()], f["closed_loop/cost"][()], rtol=1e-9)
        aware = f["closed_loop/cost"][()]

    cfg = load_config(path)
    p = build_problem(cfg, build_model(cfg.model, base_dir=cfg.base_dir))
    nom = nominal_from(read_artifact(run / "nominal.h5", "nominal"), p, states=True)
    rom = rom_from(read_artifact(run / "rom.h5", "rom"), p)
    g = gains_from(read_artifact(run / "gains.h5", "gains"), rom)
    L, _ = lqr_gains(rom.A, rom.B, g.Q[:-1], p.R, g.Q[-1])
    st = simulate(p.model, LQGController(rom.A, rom.B, rom.C, L, g.K), nom, p.cost, noise_of(p),
                  RunPlan(cfg.evaluate.runs, cfg.evaluate.seed, 500))
    assert np.mean(st.cost - aware) > 0.0
    assert np.mean(st.cost) > 1.02 * np.mean(aware)


def test_mpc_holds_a_rate_limit(tmp_path):
    """cost.rate_limit on a chain without actuator bounds: mpc's moves keep |u_k - u_{k-1}| within
    it at every run-step (rate_violation_fraction 0, checked again on the applied commands' mean),
    ROM-LQG's exceed it; the cost paid is small."""
    cfg = _chain_config(tmp_path, {"rate_limit": 0.05, "control_weight": 0.01},
                        controllers=("closed_loop", "open_loop", "mpc"))
    res = invoke("run", "--config", cfg, "--run-dir", tmp_path / "run", "--quiet")
    assert res.exit_code == 0, stderr_of(res)
    s = json.loads((tmp_path / "run" / "summary.json").read_text())["controllers"]
    assert s["mpc"]["rate_violation_fraction"] == 0.0
    assert s["closed_loop"]["rate_violation_fraction"] > 0.3
    assert s["open_loop"]["rate_violation_fraction"] == 0.0        # the nominal's own moves are within it
    assert s["mpc"]["expected_cost"] < 1.01 * s["closed_loop"]["expected_cost"]
    with h5py.File(tmp_path / "run" / "evaluation.h5") as f:
        u = f["mpc/control_mean"][()]
    assert np.abs(np.diff(u, axis=0)).max() <= 0.05 * (1 + 1e-9)


@pytest.mark.parametrize("cost, extra, needle", [
    ({"rate_limit": 0.0}, {}, "cost.rate_limit"),
    ({"rate_limit": [0.1, 0.2, 0.3]}, {}, "cost.rate_limit: expected a number or a list of 2, got a list of 3"),
    ({"rate_limit": 0.1, "u_lower": -1.0}, {},
     "cost.rate_limit: mpc holds a rate limit only on moves without actuator bounds in force"),
    ({"rate_limit": 0.1, "performance_upper": 5.0}, {},
     "cost.rate_limit: mpc holds a rate limit only on moves without output bounds"),
])
def test_a_rate_limit_mpc_cannot_hold_is_one_line(tmp_path, cost, extra, needle):
    cfg = _chain_config(tmp_path, cost, controllers=("closed_loop", "mpc"), **extra)
    res = invoke("run", "--config", cfg, "--run-dir", tmp_path / "run")
    assert res.exit_code == 2
    err = stderr_of(res)
    assert needle in err and "Traceback" not in err and err.count("\n") == 1, err


def test_replan_on_a_region_with_a_rate_weight_through_the_cli(tmp_path):
    """replan takes the general task: on a region with a rate weight (POD outputs), a trigger that
    never fires is ROM-LQG run by run (the rate gains' feedback included); one that fires replans
    (on the task's own cost: tests/numerics/test_replan.py has the exact optimum) and stays within
    0.5 % of ROM-LQG (replanning does not help a nominal that is already the optimum)."""
    pod = {"p": 10, "q": 10, "performance_outputs": {"kind": "pod", "modes": 8}}
    cost = {"state_weight": "front", "target": 1.5, "rate_weight": 0.5, "control_weight": [[0.02, 0.0], [0.0, 0.01]]}
    never = _chain_config(tmp_path, cost, controllers=("closed_loop", "replan"), identify=pod)
    data = yaml.safe_load(never.read_text())
    data["evaluate"]["replan"] = {"threshold": 1e300}
    write_yaml(never, data)
    res = invoke("run", "--config", never, "--run-dir", tmp_path / "never", "--quiet")
    assert res.exit_code == 0, stderr_of(res)
    with h5py.File(tmp_path / "never" / "evaluation.h5") as f:
        np.testing.assert_allclose(f["replan/cost"][()], f["closed_loop/cost"][()], rtol=1e-12)
    data["evaluate"]["replan"] = {"threshold": 1e-3, "min_gap": 5, "block": 2, "iterations": 3}
    write_yaml(never, data)
    res = invoke("evaluate", "--config", never, "--run-dir", tmp_path / "never", "--quiet")
    assert res.exit_code == 0, stderr_of(res)
    s = json.loads((tmp_path / "never" / "summary.json").read_text())["controllers"]
    assert s["replan"]["replans_mean"] > 0
    assert s["replan"]["expected_cost"] == pytest.approx(s["closed_loop"]["expected_cost"], rel=5e-3)


def test_mpc_takes_y0_where_the_design_does(tmp_path):
    """design.measure_initial on a system with an initial spread (the ROM has coordinates for x_0):
    the ROM filter's K[0] takes y_0 before u_0, and mpc without bounds over the whole run is
    ROM-LQG run by run only if it takes y_0 too (replan's filter shares the same step,
    numerics/control/lqg.py InitialMeasurement)."""
    path = write_yaml(tmp_path / "b.yaml", {
        "model": {"factory": "tests.plugins.benchmark:make"}, "horizon": {"steps": 25},
        "optimize": {"max_iter": 2, "ensemble_size": 8}, "identify": {"p": 6, "q": 6},
        "design": {"measure_initial": True},
        "evaluate": {"runs": 100, "controllers": ["closed_loop", "mpc"], "figures": False,
                     "mpc": {"horizon": 25, "tol": 1e-12}}})
    res = invoke("run", "--config", path, "--run-dir", tmp_path / "run", "--quiet")
    assert res.exit_code == 0, stderr_of(res)
    with h5py.File(tmp_path / "run" / "gains.h5") as g:
        assert np.abs(g["K"][0]).max() > 0
    with h5py.File(tmp_path / "run" / "evaluation.h5") as f:
        np.testing.assert_allclose(f["mpc/cost"][()], f["closed_loop/cost"][()], rtol=1e-9)
