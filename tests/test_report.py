"""The report: figures and report.md rendered from a synthetic run directory (no pipeline run)."""

import json
import re
import shutil

import numpy as np
import pytest

from soc_cli.artifacts import Provenance, write_artifact
from soc_cli.errors import ArtifactError
from soc_cli.numerics.tvera import rom_markov
from soc_cli.report.render import error_state, render_report

N, N_X, N_U, N_Y, R, RUNS, DT = 12, 8, 2, 2, 3, 20, 0.5
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
FIGURES = ["nominal_belief", "nominal_control", "markov_comparison", "mean_vs_nominal", "error_at_0.4L",
           "error_at_0.9L", "hankel_singular_values", "in_band_fraction"]
STAGES = {"optimize": 1.2345, "identify": 0.0567, "design": 0.00891, "evaluate": 3.21}
CONFIG_YAML = """\
model:
  name: toy
horizon:
  steps: 12
noise:
  process_cov: 0.5
  measurement_cov: [1.0, 2.0]
  initial_cov: 0.0
evaluate:
  runs: 20
  seed: 3
"""
# Headline numbers, with the strings the report must show for them (4 significant digits for
# the cost, 3 for its std and the rms error, percentages with one decimal).
METRICS = {
    "closed_loop": ({"expected_cost": 123.456789, "cost_std": 4.56789, "in_band_fraction": 0.875, "rms_error": 0.123456},
                    ("123.5 ± 4.57", "87.5%", "0.123")),
    "open_loop": ({"expected_cost": 234.5678, "cost_std": 45.678, "in_band_fraction": 0.25, "rms_error": 1.98765},
                  ("234.6 ± 45.7", "25.0%", "1.99")),
    "oracle": ({"expected_cost": 120.0, "cost_std": 3.0, "in_band_fraction": 0.9, "rms_error": 0.1},
               ("120 ± 3", "90.0%", "0.1")),
}


def _ltv(rng):
    """A small stable LTV system whose Markov parameters are known exactly."""
    A = np.stack([0.8 * np.eye(R) + 0.05 * np.sin(0.3 * k) * np.roll(np.eye(R), 1, axis=1) for k in range(N)])
    B = rng.standard_normal((N, R, N_U))
    C = rng.standard_normal((N + 1, N_Y, R))
    return A, B, C


def _write_run(run_dir, *, band=True, controllers=("closed_loop", "open_loop", "oracle"), metric_scale=1.0):
    rng = np.random.default_rng(0)
    prov = Provenance(config_yaml=CONFIG_YAML, config_sha256="x", seed=0, upstream_sha256={})
    t = np.arange(N + 1) * DT
    coords = np.arange(N_X) * 0.075 if band else np.arange(N_X, dtype=float)
    x = 100.0 + 50.0 * (1 - np.exp(-t[:, None] / 2.0)) * np.ones(N_X)
    u = np.abs(rng.standard_normal((N, N_U)))
    y = x[:, [2, 6]]
    history = 1000.0 / (1.0 + np.arange(6)) ** 2
    write_artifact(run_dir / "nominal.h5", "nominal", {
        "u": (u, "time,input"), "x": (x, "time,state"), "y": (y, "time,output"),
        "belief_mean": (x + 0.01, "time,state"), "belief_std": (np.full_like(x, 0.5), "time,state"),
        "cost_history": (history, "iteration"), "steps_history": (np.arange(6) * 100, "iteration"),
    }, {"cost": history[-1], "iterations": 5, "converged": True, "method": "lbfgsb", "model_steps": 500,
        "wall_time_s": STAGES["optimize"], "dt": DT}, prov)

    A, B, C = _ltv(rng)
    order = np.full(N + 1, R)
    order[0] = 0
    order[1] = 2
    sv = np.zeros((N + 1, 6))
    sv[1:, :3] = [3.0, 1.0, 0.2]
    sv[1:, 3:] = 1e-15
    sv[1, 2:] = 0.0
    write_artifact(run_dir / "rom.h5", "rom", {
        "markov": (rom_markov(A, B, C), "time,time,output,input"), "A": (A, "time,rom,rom"),
        "B": (B, "time,rom,input"), "C": (C, "time,output,rom"), "order": (order, "time"),
        "singular_values": (sv, "time,index"),
    }, {"p": 3, "q": 3, "impulse": 0.01, "markov_rel_error": 1.5e-15, "roundoff_floor": 1e-12,
        "rank_tol": 1e-8, "model_steps": 77, "wall_time_s": STAGES["identify"]}, prov)

    write_artifact(run_dir / "gains.h5", "gains", {
        "L": (np.zeros((N, N_U, R)), "time,input,rom"), "K": (np.zeros((N + 1, R, N_Y)), "time,rom,output"),
        "S": (np.zeros((N + 1, R, R)), "time,rom,rom"), "P": (np.zeros((N + 1, R, R)), "time,rom,rom"),
    }, {"wall_time_s": STAGES["design"]}, prov)

    summary = {
        "controllers": {}, "rom": {"order": R, "markov_rel_error": 1.5e-15}, "runs": RUNS, "seed": 3,
        "timing_s": STAGES,
    }
    datasets = {"time": (t, "time"), "coords": (coords, "state"), "target": (np.full(N_X, 150.0), "state")}
    for n, name in enumerate(controllers):
        metrics = dict(METRICS[name][0])
        metrics["expected_cost"] *= metric_scale
        if not band:
            metrics["in_band_fraction"] = None
        summary["controllers"][name] = metrics
        spread = 0.5 * (n + 1)
        group = {
            "state_mean": (x + 0.1 * spread, "time,state"), "state_std": (np.full_like(x, spread), "time,state"),
            "error_mean": (np.full_like(x, 0.1 * spread), "time,state"),
            "error_std": (np.full_like(x, spread), "time,state"),
            "first_run_error": (spread * rng.standard_normal(x.shape), "time,state"),
            "control_mean": (u, "time,input"), "control_std": (np.full_like(u, 0.1), "time,input"),
            "cost": (metrics["expected_cost"] + metrics["cost_std"] * rng.standard_normal(RUNS), "run"),
        }
        if band:
            group["in_band"] = (rng.random(RUNS) < metrics["in_band_fraction"], "run")
        datasets[name] = group
    write_artifact(run_dir / "evaluation.h5", "evaluation", datasets, {
        "band": 3.0 if band else float("nan"), "hold_start": 3.0 if band else float("nan"), "dt": DT,
        "coords_unit": "m" if band else "index", "input_names": json.dumps(["heater A", "heater B"]),
        "output_names": json.dumps(["sensor A", "sensor B"]), "model_label": "toy", "runs": RUNS,
        "controllers": json.dumps(list(controllers)), "summary_json": json.dumps(summary),
        "model_steps": 4321, "wall_time_s": STAGES["evaluate"],
    }, prov)
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return run_dir


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    run_dir = _write_run(tmp_path_factory.mktemp("full"))
    return run_dir, render_report(run_dir)


@pytest.fixture(scope="module")
def reduced_run(tmp_path_factory):
    """No band (in_band absent, band nan), index coordinates, no oracle."""
    run_dir = _write_run(tmp_path_factory.mktemp("reduced"), band=False, controllers=("closed_loop", "open_loop"))
    return run_dir, render_report(run_dir)


def _report(run_dir):
    return (run_dir / "report.md").read_text()


@pytest.mark.parametrize("which", ["full_run", "reduced_run"])
def test_every_figure_is_a_valid_png(which, request):
    run_dir, written = request.getfixturevalue(which)
    expected = [run_dir / "figures" / f"{name}.png" for name in FIGURES] + [run_dir / "report.md"]
    assert written == expected
    for path in expected[:-1]:
        data = path.read_bytes()
        assert data[:8] == PNG_MAGIC, path
        assert len(data) > 5000, path


@pytest.mark.parametrize("which", ["full_run", "reduced_run"])
def test_inlined_figures_exist(which, request):
    run_dir, _ = request.getfixturevalue(which)
    inlined = re.findall(r"!\[[^\]]+\]\(([^)]+)\)", _report(run_dir))
    assert sorted(inlined) == sorted(f"figures/{name}.png" for name in FIGURES)
    assert all((run_dir / path).is_file() for path in inlined)


def test_metrics_table_shows_the_summary(full_run):
    text = _report(full_run[0])
    for name, (_, (cost, in_band, rms)) in METRICS.items():
        row = next(line for line in text.splitlines() if line.startswith("|") and f"`{name}`" in line)
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert cells[1:] == [cost, in_band, rms], row


def test_problem_and_sections(full_run):
    text = _report(full_run[0])
    assert text.startswith("# ")
    for fact in ("n_x = 8", "n_u = 2", "n_y = 2", "N = 12", "dt = 0.5 s", "W = 0.5·I_2", "V = diag(1, 2)",
                 "20 times", "p = 3, q = 3", "max r = 3", "from 0 to 3", "`lbfgsb`, 5 iterations, converged",
                 "1000 -> 27.78"):
        assert fact in text, fact


def test_timing_lists_every_stage(full_run):
    text = _report(full_run[0])
    timing = text.split("## Timing", 1)[1].split("##", 1)[0]
    rows = {c[0]: c[1:] for c in ([x.strip() for x in line.strip("|").split("|")]
                                  for line in timing.splitlines() if line.startswith("|"))}
    assert rows["optimize"] == ["1.23", "500"]
    assert rows["identify"] == ["0.0567", "77"]
    assert rows["design"] == ["0.00891", "—"]
    assert rows["evaluate"] == ["3.21", "4,321"]
    assert rows["total"] == ["4.51", "4,898"]


def test_reading_is_generated_from_the_numbers(full_run):
    reading = _report(full_run[0]).split("## Reading the results", 1)[1]
    assert "from 234.6 (open loop) to 123.5 (-47.4%" in reading
    assert "87.5% of closed-loop runs meet the task, against 25.0% in open loop" in reading
    assert "closed-loop cost is +2.9%" in reading       # 123.456789 / 120 - 1


def test_missing_band_and_oracle(reduced_run):
    text = _report(reduced_run[0])
    rows = [line for line in text.splitlines() if line.startswith("| ") and "`" in line]
    assert len(rows) == 2 and all(" n/a " in row for row in rows)
    assert "oracle" not in text.split("## Reading the results", 1)[1]
    assert "no band" in text


def test_error_state_at_paper_positions():
    """heat1d's grid: 100 nodes x_i = i L/100 (x = L is the boundary): 0.4 L and 0.9 L are nodes 40 and 90."""
    coords = np.arange(100) * 0.006
    assert error_state(coords, 0.4) == 40
    assert error_state(coords, 0.9) == 90


def test_rerender_overwrites_cleanly(tmp_path):
    run_dir = _write_run(tmp_path, controllers=("closed_loop", "oracle"))
    first = render_report(run_dir)
    # The run is evaluated again with other numbers and without open loop; the report follows.
    _write_run(run_dir, controllers=("oracle",), metric_scale=2.0)
    (run_dir / "figures" / "error_at_0.4L.png").write_bytes(PNG_MAGIC + b"stale")
    second = render_report(run_dir)
    assert set(second) < set(first)
    assert not (run_dir / "figures" / "error_at_0.4L.png").exists()   # nothing to show: removed
    text = _report(run_dir)
    assert "`closed_loop`" not in text and "240 ± 3" in text
    leftovers = [p.name for d in (run_dir, run_dir / "figures") for p in d.iterdir() if ".tmp." in p.name]
    assert leftovers == []


def test_missing_artifact_is_reported(full_run, tmp_path):
    run_dir = tmp_path / "copy"
    shutil.copytree(full_run[0], run_dir)
    (run_dir / "rom.h5").unlink()
    with pytest.raises(ArtifactError, match="rom.h5"):
        render_report(run_dir)
