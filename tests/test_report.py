"""The report: figures and report.md rendered from synthetic run directories (no pipeline run), and
``soc inspect``'s text."""

import json
import re
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from matplotlib.colors import to_hex

from soc_cli.artifacts import Artifact, Provenance, read_artifact, write_artifact
from soc_cli.errors import ArtifactError
from soc_cli.numerics.linear import rom_markov
from soc_cli.report.fig_fields import MAX_PIXELS
from soc_cli.report.inspect import describe
from soc_cli.report.load import build_run, load_run
from soc_cli.report.render import FIGURES as BUILDERS
from soc_cli.report.render import error_state, render_report

N, N_X, N_U, N_Y, R, RUNS, DT = 12, 8, 2, 2, 3, 20, 0.5
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
# The figures of a 1-D run, in the report's order (their file names are users' links).
FIGURES = ["nominal_belief", "nominal_control", "markov_comparison", "mean_vs_nominal", "error_at_0.4L",
           "error_at_0.9L", "applied_control", "hankel_singular_values", "in_band_fraction"]
# The figures of a 2-D model (on a grid or scattered): maps, and the error at the worst point.
FIELD_FIGURES = ["field_nominal", "nominal_control", "markov_comparison", "field_mean", "field_std", "error_at_worst",
                 "field_worst_deviation", "applied_control", "hankel_singular_values", "in_band_fraction"]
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
    "mpc": ({"expected_cost": 110.0, "cost_std": 2.0, "in_band_fraction": 0.95, "rms_error": 0.09},
            ("110 ± 2", "95.0%", "0.09")),
}


def _ltv(rng):
    """A small stable LTV system whose Markov parameters are known exactly."""
    A = np.stack([0.8 * np.eye(R) + 0.05 * np.sin(0.3 * k) * np.roll(np.eye(R), 1, axis=1) for k in range(N)])
    B = rng.standard_normal((N, R, N_U))
    C = rng.standard_normal((N + 1, N_Y, R))
    return A, B, C


def _write_run(run_dir, *, band=True, controllers=("closed_loop", "open_loop", "oracle"), metric_scale=1.0,
               grid=None, attrs=None, extra_metrics=None, timing=None, scattered=False, summary_extra=None):
    """A synthetic run directory. ``grid=(rows, cols)``: a 2-D model whose state i = row * cols + col
    sits at (x, y) = (0.1 col, 0.2 row) and varies along both axes; ``attrs``: extra (new) root
    attributes of evaluation.h5; ``extra_metrics``: controller -> more summary.json entries."""
    rng = np.random.default_rng(0)
    prov = Provenance(config_yaml=CONFIG_YAML, config_sha256="x", seed=0, upstream_sha256={})
    t = np.arange(N + 1) * DT
    if grid is None:
        n_x = N_X
        coords = np.arange(n_x) * 0.075 if band else np.arange(n_x, dtype=float)
        shape = np.zeros(n_x)
    else:
        n_x = grid[0] * grid[1]
        row, col = np.divmod(np.arange(n_x), grid[1])
        coords = np.stack([0.1 * col, 0.2 * row], axis=1)
        shape = 10.0 * row + col
        if scattered:     # the same nodes jittered and shuffled: no grid to reshape onto
            order = np.random.default_rng(5).permutation(n_x)
            coords = (coords + 0.02 * np.random.default_rng(6).standard_normal(coords.shape))[order]
            shape = shape[order]
    x = 100.0 + 50.0 * (1 - np.exp(-t[:, None] / 2.0)) * np.ones(n_x) + shape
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
        "timing_s": dict(timing or STAGES), **(summary_extra or {}),
    }
    datasets = {"time": (t, "time"), "target": (np.full(n_x, 150.0), "state"),
                "coords": (coords, "state" if coords.ndim == 1 else "state,dim")}
    for n, name in enumerate(controllers):
        metrics = dict(METRICS[name][0])
        metrics["expected_cost"] *= metric_scale
        if not band:
            metrics["in_band_fraction"] = None
        metrics.update((extra_metrics or {}).get(name, {}))
        summary["controllers"][name] = metrics
        spread = 0.5 * (n + 1)
        group = {
            "state_mean": (x + 0.1 * spread, "time,state"),
            "state_std": (np.full_like(x, spread) + shape, "time,state"),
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
        **({} if grid is None or scattered else {"grid_shape": json.dumps(list(grid))}), **(attrs or {}),
    }, prov)
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return run_dir


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    run_dir = _write_run(tmp_path_factory.mktemp("full"))
    return run_dir, render_report(run_dir)


@pytest.fixture(scope="module")
def reduced_run(field_run, tmp_path_factory):
    """No band (in_band absent, band nan), index coordinates, no oracle; written over a copy of
    the plate's rendered run directory, so it also shows a re-render (test_rerender_...)."""
    run_dir = tmp_path_factory.mktemp("reduced") / "run"
    shutil.copytree(field_run[0], run_dir)
    _write_run(run_dir, band=False, controllers=("closed_loop", "open_loop"), metric_scale=2.0)
    return run_dir, render_report(run_dir)


def _report(run_dir):
    return (run_dir / "report.md").read_text()


def _inlined(run_dir):
    """The images report.md shows, in order (captions may hold brackets: "[K]")."""
    return re.findall(r"^!\[.+\]\((figures/[^)]+)\)$", _report(run_dir), flags=re.M)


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
    inlined = _inlined(run_dir)
    assert sorted(inlined) == sorted(f"figures/{name}.png" for name in FIGURES)
    assert all((run_dir / path).is_file() for path in inlined)


def test_metrics_table_shows_the_summary(full_run):
    text = _report(full_run[0])
    for name in ("closed_loop", "open_loop", "oracle"):
        _, (cost, in_band, rms) = METRICS[name]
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


def test_missing_artifact_is_reported(full_run, tmp_path):
    run_dir = tmp_path / "copy"
    shutil.copytree(full_run[0], run_dir)
    (run_dir / "rom.h5").unlink()
    with pytest.raises(ArtifactError, match="rom.h5"):
        render_report(run_dir)


def test_markov_comparison_leaves_out_unmeasured_lags(full_run):
    """With identify.max_lag = 2 the experiments of h[N, j] cover lags N - j - 1 <= 2 only."""
    run = load_run(full_run[0])
    fig, _ = BUILDERS["markov_comparison"](run)
    assert len(fig.axes[0].get_lines()[0].get_xdata()) == N
    run.rom.attrs["max_lag"] = 2
    fig, _ = BUILDERS["markov_comparison"](run)
    assert list(fig.axes[0].get_lines()[0].get_xdata()) == [N - 3, N - 2, N - 1]


# --- labels, units and controllers from the model ---------------------------------------------

NEW_ATTRS = ("state_name", "state_unit", "input_name", "controller_labels", "grid_shape")
LABELLED = {
    "state_name": "concentration", "state_unit": "mol/L", "input_name": "inflow", "coords_unit": "cm",
    "controller_labels": json.dumps({"mpc": "MPC (receding horizon)", "closed_loop": "ROM feedback",
                                     "open_loop": "nominal only"}),
}


@pytest.fixture(scope="module")
def labelled_run(tmp_path_factory):
    """A model that names its state, units and controllers; a new controller (mpc) listed first;
    per-controller Monte Carlo time and saturation; the oracle's linearization timed."""
    run_dir = _write_run(
        tmp_path_factory.mktemp("labelled"), controllers=("mpc", "closed_loop", "open_loop"), attrs=LABELLED,
        extra_metrics={"mpc": {"seconds": 2.5, "saturated_fraction": 0.125}, "closed_loop": {"seconds": 0.0123}},
        timing={**STAGES, "oracle_linearization": 0.789})
    return run_dir, render_report(run_dir)


def _rows(text, section):
    body = text.split(f"## {section}", 1)[1].split("\n##", 1)[0]
    return [[c.strip() for c in line.strip("|").split("|")] for line in body.splitlines() if line.startswith("|")]


def _legend(ax):
    return [t.get_text() for t in ax.get_legend().get_texts()]


def test_labels_and_units_come_from_the_evaluation(labelled_run):
    run_dir, written = labelled_run
    text = _report(run_dir)
    assert "°F" not in text and "temperature" not in text.lower()
    assert "every state to 150 ± 3 mol/L" in text
    assert "of concentration [mol/L] over position and time" in text
    rows = {r[0]: r[1:] for r in _rows(text, "Results")}
    assert rows["controller"] == ["expected cost ± std", "in band", "rms error", "time [s]", "saturated"]
    assert rows["MPC (receding horizon), `mpc`"] == ["110 ± 2", "95.0%", "0.09", "2.5", "12.5%"]
    assert rows["ROM feedback, `closed_loop`"] == ["123.5 ± 4.57", "87.5%", "0.123", "0.0123", "n/a"]
    assert rows["nominal only, `open_loop`"][-2:] == ["n/a", "n/a"]
    reading = text.split("## Reading the results", 1)[1]
    assert "the expected cost of MPC (receding horizon) is 110 (-10.9%" in reading   # 110 / 123.456789 - 1


def test_figures_use_the_labels_and_the_listed_colours(labelled_run):
    run = load_run(labelled_run[0])
    fig, _ = BUILDERS["mean_vs_nominal"](run)
    ax = fig.axes[0]
    assert ax.get_ylabel() == "concentration [mol/L]" and ax.get_xlabel() == "position [cm]"
    mpc = next(line for line in ax.get_lines() if line.get_label().startswith("MPC (receding horizon), mean"))
    assert to_hex(mpc.get_color()) == to_hex("C0")          # mpc is listed first
    fig, _ = BUILDERS["error_at_0.4L"](run)
    ax = fig.axes[0]
    assert ax.get_ylabel() == "concentration error [mol/L]" and "x = 0.225 cm" in ax.get_title()
    assert {"MPC (receding horizon): one run", "nominal only: one run"} <= set(_legend(ax))
    fig, _ = BUILDERS["nominal_control"](run)
    assert fig.axes[0].get_ylabel() == "inflow u"
    fig, _ = BUILDERS["in_band_fraction"](run)
    ticks = [t.get_text() for t in fig.axes[0].get_xticklabels()]
    assert ticks == ["MPC\n(receding horizon)", "ROM feedback", "nominal only"]
    assert [to_hex(p.get_facecolor()) for p in fig.axes[0].patches] == [to_hex(f"C{i}") for i in range(3)]


def test_oracle_linearization_is_a_line_under_evaluate(labelled_run):
    rows = _rows(_report(labelled_run[0]), "Timing")
    names = [r[0] for r in rows]
    i = names.index("evaluate")
    assert names[i + 1] == "└ oracle linearization" and rows[i + 1][1:] == ["0.789", "—"]
    assert dict((r[0], r[1:]) for r in rows)["total"] == ["4.51", "4,898"]    # not counted twice


def test_an_old_evaluation_falls_back_to_generic_labels(full_run):
    run_dir, _ = full_run
    attrs = read_artifact(run_dir / "evaluation.h5", "evaluation").attrs
    assert not set(NEW_ATTRS) & set(attrs)                  # written as before these attributes
    run = load_run(run_dir)
    fig, _ = BUILDERS["mean_vs_nominal"](run)
    assert fig.axes[0].get_ylabel() == "state"
    # no controller_labels attribute: the registry's label for the controllers it knows
    assert "ROM-LQG (closed loop), mean of 20" in _legend(fig.axes[0])
    fig, _ = BUILDERS["error_at_0.9L"](run)
    assert fig.axes[0].get_ylabel() == "state error x - x_nominal"
    assert "ROM-LQG (closed loop): one run" in _legend(fig.axes[0])
    assert BUILDERS["nominal_control"](run)[0].axes[0].get_ylabel() == "input u"
    text = _report(run_dir)
    assert "| ROM-LQG (closed loop), `closed_loop` |" in text and "of state over position and time" in text
    assert not list((run_dir / "figures").glob("field_*"))


# --- a 2-D model: field maps ------------------------------------------------------------------

GRID = (3, 4)


@pytest.fixture(scope="module")
def field_run(tmp_path_factory):
    """A plate; its figures/ holds a stale 1-D figure that the plate cannot show."""
    run_dir = _write_run(tmp_path_factory.mktemp("field"), grid=GRID, attrs={"state_name": "temperature",
                                                                            "state_unit": "K"})
    (run_dir / "figures").mkdir()
    (run_dir / "figures" / "nominal_belief.png").write_bytes(PNG_MAGIC + b"stale")
    return run_dir, render_report(run_dir)


def test_a_plate_gets_field_maps_instead_of_profiles(field_run):
    run_dir, written = field_run
    shown = FIELD_FIGURES
    assert [p.stem for p in written[:-1]] == shown
    for path in written[:-1]:
        assert path.read_bytes()[:8] == PNG_MAGIC, path
    inlined = _inlined(run_dir)
    assert inlined == [f"figures/{name}.png" for name in shown]
    assert not (run_dir / "figures" / "nominal_belief.png").exists()      # stale: removed


def test_rerender_overwrites_cleanly(field_run, reduced_run):
    """The plate's run evaluated again on a rod, with other numbers and without the oracle: the
    report follows, and the figures the run cannot show any more are removed."""
    run_dir, written = reduced_run
    assert {p.stem for p in field_run[1]} - {p.stem for p in written} == {
        "field_nominal", "field_mean", "field_std", "field_worst_deviation", "error_at_worst"}
    assert not list((run_dir / "figures").glob("field_*"))
    text = _report(run_dir)
    assert "`oracle`" not in text and "246.9 ± 4.57" in text           # 2 x 123.456789
    leftovers = [p.name for d in (run_dir, run_dir / "figures") for p in d.iterdir() if ".tmp." in p.name]
    assert leftovers == []


def _maps(fig):
    return [ax for ax in fig.axes if ax.images]


@pytest.mark.parametrize("name, dataset, colorbar", [
    ("field_nominal", ("x",), "temperature [K]"),
    ("field_mean", ("closed_loop", "state_mean"), "mean temperature [K]"),
    ("field_std", ("closed_loop", "state_std"), "std of temperature [K]"),
])
def test_field_maps_are_the_states_on_the_grid(field_run, name, dataset, colorbar):
    """Row = y, column = x (C order), at t = 0, the hold start and the end, extent from coords."""
    run_dir, _ = field_run
    kind = "nominal" if dataset == ("x",) else "evaluation"
    data = read_artifact(run_dir / f"{kind}.h5", kind).data
    for key in dataset:
        data = data[key]
    fig, caption = BUILDERS[name](load_run(run_dir))
    maps = _maps(fig)
    assert [ax.get_title() for ax in maps] == ["t = 0 s", "t = 3 s", "t = 6 s"]
    for ax, k in zip(maps, (0, 6, 12)):
        image = ax.images[0]
        np.testing.assert_array_equal(image.get_array(), data[k].reshape(GRID))
        assert image.origin == "lower"
        np.testing.assert_allclose(image.get_extent(), [-0.05, 0.35, -0.1, 0.5])
    assert maps[0].get_xlabel() == "x [m]" and maps[0].get_ylabel() == "y [m]"
    bars = [ax for ax in fig.axes if not ax.images]
    assert [ax.get_ylabel() for ax in bars] == [colorbar]


def test_error_positions_on_a_plate(field_run):
    """x = 0.1 col over 4 columns spans [0, 0.4], y = 0.2 row over 3 rows [0, 0.6]: 0.4 of the
    domain is (0.16, 0.24) -> (col 2, row 1), 0.9 is (0.36, 0.54) -> (col 3, row 2)."""
    run = load_run(field_run[0])
    assert error_state(run.coords, 0.4) == 1 * 4 + 2
    assert error_state(run.coords, 0.9) == 2 * 4 + 3
    # on a plate the fractions of a diagonal mean nothing: no (e)-(f), the worst point instead
    assert BUILDERS["error_at_0.4L"](run) is None and BUILDERS["error_at_0.9L"](run) is None


def _memory_run(rows, cols, steps=2, positions=True):
    """A plate's Run built in memory (no files): what the field maps read, and little else."""
    n_x = rows * cols
    row, col = np.divmod(np.arange(n_x), cols)
    state = np.stack([np.sin(row / 50.0) + col / cols + k for k in range(steps)])
    small = {"u": np.zeros((steps - 1, 1)), "y": np.zeros((steps, 1))}
    nominal = Artifact(Path("nominal.h5"), "nominal", {"x": state, **small}, {})
    coords = np.stack([col * 1e-3, row * 1e-3], axis=1) if positions else np.arange(n_x, dtype=float)
    evaluation = Artifact(Path("evaluation.h5"), "evaluation", {
        "time": np.arange(steps) * 1.0, "coords": coords, "target": np.zeros(n_x),
        "closed_loop": {"state_mean": state + 1.0, "state_std": np.abs(state)},
    }, {"grid_shape": json.dumps([rows, cols]), "coords_unit": "m" if positions else "index",
        "controllers": '["closed_loop"]'})
    summary = {"controllers": {"closed_loop": {"expected_cost": 1.0, "cost_std": 0.0}}}
    return build_run(Path("."), {"nominal": nominal, "rom": None, "gains": None, "evaluation": evaluation}, summary)


def test_field_maps_of_a_large_grid_are_thinned():
    """A 1000 x 1000 plate: each drawn map is a strided view of one time step."""
    run = _memory_run(1000, 1000)
    fig, _ = BUILDERS["field_mean"](run)
    fig.canvas.draw()
    mean = run.group("closed_loop")["state_mean"]
    for ax, k in zip(_maps(fig), (0, 1)):
        drawn = ax.images[0].get_array()
        assert max(drawn.shape) <= MAX_PIXELS
        np.testing.assert_array_equal(drawn, mean[k].reshape(1000, 1000)[::3, ::3])


def test_a_grid_without_positions_is_mapped_on_its_indices():
    run = _memory_run(3, 4, positions=False)
    assert run.is_field
    fig, _ = BUILDERS["field_nominal"](run)
    ax = _maps(fig)[0]
    np.testing.assert_allclose(ax.images[0].get_extent(), [-0.5, 3.5, -0.5, 2.5])
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("column index", "row index")
    assert error_state(run.coords, 0.9) == 2 * 4 + 3


# --- soc inspect ------------------------------------------------------------------------------

def test_inspect_reports_the_sample_std_of_the_cost(full_run):
    path = full_run[0] / "evaluation.h5"
    groups = read_artifact(path, "evaluation").data
    lines = describe(path, show_config=False).splitlines()
    for name in ("closed_loop", "open_loop", "oracle"):
        cost = groups[name]["cost"]
        sample, population = f"{np.std(cost, ddof=1):.3g}", f"{np.std(cost):.3g}"
        assert sample != population                          # the check tells them apart
        line = next(line for line in lines if line.startswith(f"{name}:"))
        assert f"+/- {sample} " in line, line


def test_inspect_seed_and_overrides(full_run, tmp_path):
    run_dir = tmp_path / "copy"
    shutil.copytree(full_run[0], run_dir)
    assert "; seed 0" in describe(run_dir / "nominal.h5", show_config=False)
    path = run_dir / "gains.h5"
    with h5py.File(path, "r+") as fh:            # as written before a missing seed meant "none"
        fh.attrs["seed"] = -1
    text = describe(path, show_config=False)
    assert "seed -1" not in text and "; seed: none (this stage draws no random numbers)" in text
    assert "overrides" not in text
    with h5py.File(path, "r+") as fh:
        del fh.attrs["seed"]
        fh.attrs["overrides"] = json.dumps({"optimize.seed": 5, "evaluate.controllers": ["mpc"]})
    lines = describe(path, show_config=False).splitlines()
    assert any(line.endswith("; seed: none (this stage draws no random numbers)") for line in lines)
    line = next(line for line in lines if line.startswith("overrides"))
    assert line.startswith("overrides (command line): ")
    assert "optimize.seed = 5" in line and 'evaluate.controllers = ["mpc"]' in line


@pytest.mark.parametrize("fixture", ["full_run", "field_run"])
def test_a_report_from_datasets_left_on_disk_is_the_same(fixture, request, tmp_path, monkeypatch):
    """At 10^6 states the report reads a few rows of each state-sized dataset, not the files:
    with every dataset lazy, the same report and the same figures come out."""
    import shutil

    import soc_cli.report.load as load

    run_dir = request.getfixturevalue(fixture)
    run_dir = run_dir[0] if isinstance(run_dir, tuple) else run_dir
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    monkeypatch.setattr(load, "LAZY_BYTES", 0)
    render_report(copy)
    assert _report(copy) == _report(run_dir)
    assert sorted(p.name for p in (copy / "figures").iterdir()) == sorted(p.name for p in (run_dir / "figures").iterdir())


def test_inspect_leaves_large_datasets_on_disk(full_run, monkeypatch):
    import soc_cli.report.inspect as inspect

    run_dir, _ = full_run
    monkeypatch.setattr(inspect, "LAZY_BYTES", 0)
    text = inspect.describe(run_dir / "nominal.h5", show_config=False)
    assert "not read" in text and "cost history" in text


# --- issue 17 §1.9: prose that says only what the numbers say; new figures; scattered nodes ----

def _resign(path):
    """Give every dataset of a file edited in place here its checksum again (artifacts verify
    each dataset's sha256 on read, so a test that rewrites one must sign it as soc would)."""
    from soc_cli.artifacts import _array_sha256

    with h5py.File(path, "r+") as fh:
        fh.visititems(lambda name, item: item.attrs.__setitem__("sha256", _array_sha256(item[()]))
                      if isinstance(item, h5py.Dataset) else None)


def _patch(run_dir, costs=None, metrics=None, summary_extra=None, rom_datasets=None):
    """Overwrite controllers' per-run costs in evaluation.h5 and their metrics in summary.json."""
    summary = json.loads((run_dir / "summary.json").read_text())
    with h5py.File(run_dir / "evaluation.h5", "r+") as fh:
        for name, cost in (costs or {}).items():
            fh[name]["cost"][...] = cost
            summary["controllers"][name]["expected_cost"] = float(np.mean(cost))
            summary["controllers"][name]["cost_std"] = float(np.std(cost, ddof=1))
    _resign(run_dir / "evaluation.h5")
    for name, extra in (metrics or {}).items():
        summary["controllers"][name].update(extra)
    summary.update(summary_extra or {})
    (run_dir / "summary.json").write_text(json.dumps(summary))
    with h5py.File(run_dir / "evaluation.h5", "r+") as fh:   # the report trusts evaluation.h5's own copy
        fh.attrs["summary_json"] = json.dumps(summary)
    if rom_datasets:
        with h5py.File(run_dir / "rom.h5", "r+") as fh:
            for key, value in rom_datasets.items():
                fh[key] = value
        _resign(run_dir / "rom.h5")
    render_report(run_dir)
    return _report(run_dir).split("## Reading the results", 1)[1]


def test_a_tiny_but_significant_gap_is_shown_as_such(tmp_path):
    """ROM-LQG 1e-4 above the oracle in every run: 0.0001% relative, but many standard errors —
    not "+0.0% (... standard errors)", and with POD outputs not "weighting the sensors"."""
    run_dir = _write_run(tmp_path)
    base = 120.0 + np.random.default_rng(1).standard_normal(RUNS)
    offset = 1e-4 * (1.0 + 0.1 * np.random.default_rng(2).standard_normal(RUNS))
    reading = _patch(run_dir, costs={"oracle": base, "closed_loop": base + offset},
                     rom_datasets={"C_z": np.zeros((N + 1, 2, R))})
    sentence = reading.split("Against the full-order LQG oracle", 1)[1].split(". ", 1)[0]
    assert "+0.0%" not in reading
    rel = 100 * offset.mean() / base.mean()
    assert f"{rel:+.2g}%" in sentence
    assert "small but measurable price of the reduced model" in sentence
    assert "sensors" not in sentence                                   # the field is weighed via POD outputs


def test_a_sensor_only_rom_names_the_sensor_weighting_and_noise_is_no_difference(tmp_path):
    run_dir = _write_run(tmp_path)
    base = 120.0 + np.random.default_rng(1).standard_normal(RUNS)
    reading = _patch(run_dir, costs={"oracle": base, "closed_loop": base * 1.2})
    assert "the price of the reduced model and of weighting the sensors instead of the whole state" in reading
    noise = np.random.default_rng(3).standard_normal(RUNS) * 1e-3
    reading = _patch(run_dir, costs={"oracle": base, "closed_loop": base + noise - noise.mean() + 1e-6,
                                     "open_loop": base + noise[::-1] - noise.mean()})
    assert "no measurable difference" in reading and "price" not in reading
    assert "does not measurably change the expected cost" in reading and "lowers" not in reading
    assert "within the noise" in reading


@pytest.mark.parametrize("fractions, said, not_said", [
    ({"closed_loop": 0.0, "open_loop": 0.0, "oracle": 0.0}, "no command reached a bound", "was clipped to them"),
    ({"closed_loop": 0.125, "open_loop": 0.0, "oracle": 0.0},
     "was clipped to them before the process noise entered", "no command reached a bound"),
])
def test_saturation_prose_follows_the_clipped_share(tmp_path, fractions, said, not_said):
    run_dir = _write_run(tmp_path)
    reading = _patch(run_dir, metrics={c: {"saturated_fraction": f} for c, f in fractions.items()},
                     summary_extra={"saturate": True})
    assert said in reading and not_said not in reading
    assert "every applied command" not in reading
    if fractions["closed_loop"]:
        assert "ROM-LQG (closed loop) 12.5%" in reading and "open loop 0.0%" not in reading


def test_cost_parts_and_warnings_in_the_report(tmp_path):
    parts = {"state_transient": 10.0, "state_hold": 30.0, "control_transient": 50.0, "control_hold": 10.0}
    run_dir = _write_run(tmp_path, extra_metrics={"closed_loop": {"cost_parts": parts}},
                         summary_extra={"warnings": ["optimize: the planned nominal misses the band"],
                                        "nominal_cost_parts": {k: v / 10 for k, v in parts.items()}})
    render_report(run_dir)
    text = _report(run_dir)
    assert text.split("\n## ")[1].startswith("Warnings\n\n- optimize: the planned nominal misses the band")
    rows = {r[0]: r[1:] for r in _rows(text, "Where the cost comes from")}
    assert rows["ROM-LQG (closed loop), `closed_loop`"] == ["10 (10%)", "30 (30%)", "50 (50%)", "10 (10%)", "100"]
    assert rows["planned nominal (noise-free)"][-1] == "10"
    assert "open loop, `open_loop`" not in rows             # no parts recorded for it: no row


def test_applied_control_against_the_nominal_and_the_bounds(tmp_path):
    cost = {"u_lower": [0.0, -1.0], "u_upper": 20.0}
    run_dir = _write_run(tmp_path, attrs={"cost_resolved": json.dumps(cost)})
    run = load_run(run_dir)
    fig, caption = BUILDERS["applied_control"](run)
    axes = [ax for ax in fig.axes if ax.get_title()]
    assert [ax.get_title() for ax in axes] == ["heater A", "heater B"]
    ev = read_artifact(run_dir / "evaluation.h5", "evaluation").data
    u_nom = read_artifact(run_dir / "nominal.h5", "nominal")["u"]
    for j, ax in enumerate(axes):
        steps = {p.get_label(): p for p in ax.patches}
        np.testing.assert_array_equal(steps["nominal"].get_data().values, u_nom[:, j])
        np.testing.assert_array_equal(steps["ROM-LQG (closed loop): mean"].get_data().values,
                                      ev["closed_loop"]["control_mean"][:, j])
        band = steps["ROM-LQG (closed loop): ± std"].get_data()
        np.testing.assert_allclose(band.values, ev["closed_loop"]["control_mean"][:, j] + 0.1)
        np.testing.assert_allclose(band.baseline, ev["closed_loop"]["control_mean"][:, j] - 0.1)
        assert "open loop: mean" not in steps                    # its command is the nominal
        bounds = sorted(line.get_ydata()[0] for line in ax.get_lines() if "bound" in line.get_label())
        assert bounds == sorted([cost["u_lower"][j], 20.0])
    assert "control bounds (dashed)" in caption


def test_in_band_share_over_time(tmp_path):
    run_dir = _write_run(tmp_path)
    assert BUILDERS["in_band_over_time"](load_run(run_dir)) is None      # an older evaluation.h5: no share
    share = np.linspace(0.0, 1.0, N + 1)
    with h5py.File(run_dir / "evaluation.h5", "r+") as fh:
        fh["closed_loop"]["in_band_share"] = share
    _resign(run_dir / "evaluation.h5")
    fig, _ = BUILDERS["in_band_over_time"](load_run(run_dir))
    (line,) = [line for line in fig.axes[0].get_lines() if line.get_label() == "ROM-LQG (closed loop)"]
    np.testing.assert_allclose(line.get_ydata(), 100 * share)
    np.testing.assert_allclose(line.get_xdata(), np.arange(N + 1) * DT)


def _worst_by_hand(run_dir, group):
    """max over the hold (t >= 3 s, k >= 1) of |mean - target| + 2 std, per state, from the files."""
    ev = read_artifact(run_dir / "evaluation.h5", "evaluation").data
    hold = np.arange(N + 1) * DT >= 3.0
    g = ev[group]
    return (np.abs(g["state_mean"][hold] - 150.0) + 2 * g["state_std"][hold]).max(axis=0)


def test_worst_point_and_worst_deviation_map_on_a_plate(field_run):
    run_dir, _ = field_run
    run = load_run(run_dir)
    worst = _worst_by_hand(run_dir, "closed_loop")
    i = int(np.argmax(worst))
    fig, caption = BUILDERS["error_at_worst"](run)
    assert run.position(i) in fig.axes[0].get_title()
    ev = read_artifact(run_dir / "evaluation.h5", "evaluation").data
    one = [line for line in fig.axes[0].get_lines() if line.get_label() == "ROM-LQG (closed loop): one run"][0]
    np.testing.assert_array_equal(one.get_ydata(), ev["closed_loop"]["first_run_error"][:, i])
    fig, caption = BUILDERS["field_worst_deviation"](run)
    maps = _maps(fig)
    np.testing.assert_allclose(maps[1].images[0].get_array(), worst.reshape(GRID))
    x = read_artifact(run_dir / "nominal.h5", "nominal")["x"]
    hold = np.arange(N + 1) * DT >= 3.0
    np.testing.assert_allclose(maps[0].images[0].get_array(), np.abs(x[hold] - 150.0).max(axis=0).reshape(GRID))
    assert "the band is ± 3" in caption


@pytest.fixture(scope="module")
def scattered_run(tmp_path_factory):
    """The plate's nodes jittered and shuffled, without grid_shape: an unstructured mesh."""
    run_dir = _write_run(tmp_path_factory.mktemp("scattered"), grid=GRID, scattered=True)
    return run_dir, render_report(run_dir)


def test_scattered_nodes_get_field_maps_by_triangulation(scattered_run):
    run_dir, written = scattered_run
    assert [p.stem for p in written[:-1]] == FIELD_FIGURES
    run = load_run(run_dir)
    assert run.is_field and not run.is_grid and run.grid_shape == ()
    x = read_artifact(run_dir / "nominal.h5", "nominal")["x"]
    fig, caption = BUILDERS["field_nominal"](run)
    meshes = [ax for ax in fig.axes if ax.collections and ax.get_title().startswith("t = ")]
    assert [ax.get_title() for ax in meshes] == ["t = 0 s", "t = 3 s", "t = 6 s"]
    for ax, k in zip(meshes, (0, 6, 12)):
        (mesh,) = ax.collections
        np.testing.assert_array_equal(mesh.get_array(), x[k])          # node values, in node order
    tri = BUILDERS["field_nominal"].__globals__["triangulation"](run)
    np.testing.assert_array_equal(np.stack([tri.x, tri.y], axis=1), run.coords)
    assert "12 scattered nodes" in caption
    fig, _ = BUILDERS["field_worst_deviation"](run)
    mesh = [ax for ax in fig.axes if ax.collections and ax.get_title().startswith("ROM-LQG")][0].collections[0]
    np.testing.assert_allclose(mesh.get_array(), _worst_by_hand(run_dir, "closed_loop"))


@pytest.mark.parametrize("cost, subject", [
    (None, "every state"),
    ({"band": 1.0}, "every state"),
    ({"state_weight": 2.0}, "every state"),
    ({"state_weight": "core"}, "every state of the region 'core'"),
    ({"state_weight": [1.0, 0.0, 3.0, 0.0]}, "the 2 of 4 states the task weighs"),
    ({"state_weight": [1.0, 1.0, 1.0, 1.0]}, "every state"),
    ({"performance_weight": 1.0, "state_weight": 0.0}, "every performance output"),
])
def test_the_band_names_what_it_checks(cost, subject):
    """The in-band test is the one soc_cli/numerics/cost.py applies: the performance outputs when the
    task weighs them, else the states the task weighs."""
    from soc_cli.report.load import band_subject

    assert band_subject(None if cost is None else json.dumps(cost), 4) == subject
