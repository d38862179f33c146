"""The command line through click's CliRunner: help, exit codes, one-line messages, plugins."""

import h5py
import numpy as np
import pytest
import yaml

from soc_cli.artifacts import read_artifact
from tests.clirun import invoke

SMOKE = "configs/heat1d_smoke.yaml"




def write_config(path, data):
    path.write_text(yaml.safe_dump(data))
    return path


def plugin_config(tmp_path, factory="tests.plugins.linear:make_model", **extra):
    data = {
        "model": {"factory": factory, "params": {"n": 6}},
        "horizon": {"steps": 12},
        "noise": {"process_cov": 0.01, "measurement_cov": 0.01, "initial_cov": 0.0},
        "optimize": {"max_iter": 5, "ensemble_size": 8},
        "identify": {"p": 3, "q": 3},
        "evaluate": {"runs": 50, "controllers": ["closed_loop", "open_loop", "oracle"], "figures": False},
    }
    for key, value in extra.items():
        section, name = key.split("__")
        data.setdefault(section, {})[name] = value
    return write_config(tmp_path / "plugin.yaml", data)


def test_help_lists_every_stage():
    result = invoke("--help")
    assert result.exit_code == 0
    for name in ("optimize", "identify", "design", "evaluate", "run", "inspect"):
        assert name in result.output


@pytest.mark.parametrize("command", ["optimize", "identify", "design", "evaluate", "run"])
def test_stage_help(command):
    result = invoke(command, "--help")
    assert result.exit_code == 0
    assert "--config" in result.output and "--run-dir" in result.output


def test_missing_config_option_is_exit_2_one_line():
    result = invoke("optimize")
    assert result.exit_code == 2
    assert len(result.output.strip().splitlines()) == 1
    assert "--config" in result.output


def test_bad_option_value_is_exit_2():
    result = invoke("optimize", "--config", SMOKE, "--seed", "-4")
    assert result.exit_code == 2
    assert "--seed" in result.output
    assert "Traceback" not in result.output


def test_unknown_command_is_exit_2():
    result = invoke("optimise")
    assert result.exit_code == 2


def test_missing_config_file_names_it(tmp_path):
    result = invoke("optimize", "--config", tmp_path / "nope.yaml", "--run-dir", tmp_path)
    assert result.exit_code == 2
    assert "nope.yaml" in result.output and "not found" in result.output


def test_config_error_names_the_key(tmp_path):
    cfg = write_config(tmp_path / "bad.yaml", {"identify": {"p": -3}})
    result = invoke("optimize", "--config", cfg, "--run-dir", tmp_path / "run")
    assert result.exit_code == 2
    assert "identify.p" in result.output and "-3" in result.output
    assert "Traceback" not in result.output


def test_run_dir_that_is_a_file(tmp_path):
    target = tmp_path / "file"
    target.write_text("x")
    result = invoke("optimize", "--config", SMOKE, "--run-dir", target)
    assert result.exit_code == 2
    assert "not a directory" in result.output


def test_stage_without_upstream_says_what_to_run(tmp_path):
    result = invoke("identify", "--config", SMOKE, "--run-dir", tmp_path)
    assert result.exit_code == 2
    assert "nominal.h5" in result.output and "soc optimize" in result.output


def test_same_seed_same_bits(tmp_path):
    for name in ("a", "b"):
        result = invoke("optimize", "--config", SMOKE, "--run-dir", tmp_path / name, "--quiet")
        assert result.exit_code == 0, result.output
    a = read_artifact(tmp_path / "a" / "nominal.h5", "nominal")
    b = read_artifact(tmp_path / "b" / "nominal.h5", "nominal")
    for name in ("u", "x", "belief_mean", "belief_std", "cost_history"):
        assert np.array_equal(a[name], b[name]), name
    c = invoke("optimize", "--config", SMOKE, "--run-dir", tmp_path / "c", "--quiet", "--seed", "7")
    assert c.exit_code == 0
    other = read_artifact(tmp_path / "c" / "nominal.h5", "nominal")
    assert not np.array_equal(a["belief_std"], other["belief_std"])
    assert other.attrs["seed"] == 7


def test_plugin_model_end_to_end_with_generic_cost(tmp_path):
    """A plugin through factory: with no cost of its own it gets "hold the initial state"."""
    cfg = plugin_config(tmp_path)
    run_dir = tmp_path / "run"
    result = invoke("run", "--config", cfg, "--run-dir", run_dir, "--quiet")
    assert result.exit_code == 0, result.output
    nominal = read_artifact(run_dir / "nominal.h5", "nominal")
    # Holding the initial state of a decaying chain needs a non-zero control.
    assert np.abs(nominal["u"]).max() > 0
    assert nominal["cost_history"][-1] < nominal["cost_history"][0]
    # The generic default has no band: in_band_fraction is null.
    import json
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["controllers"]["closed_loop"]["in_band_fraction"] is None


def test_plugin_markov_parameters_are_exact(tmp_path):
    """For a linear black box the impulse experiments give C A^(k-j-1) B to round-off."""
    from tests.plugins.linear import LinearChain

    cfg = plugin_config(tmp_path)
    run_dir = tmp_path / "run"
    assert invoke("optimize", "--config", cfg, "--run-dir", run_dir, "--quiet").exit_code == 0
    assert invoke("identify", "--config", cfg, "--run-dir", run_dir, "--quiet").exit_code == 0
    rom = read_artifact(run_dir / "rom.h5", "rom")
    m = LinearChain(n=6)
    N = 12
    exact = np.zeros((N + 1, N, m.n_y, m.n_u))
    for k in range(N + 1):
        for j in range(k):
            exact[k, j] = m.C @ np.linalg.matrix_power(m.A, k - j - 1) @ m.B
    assert np.abs(rom["markov"] - exact).max() < 1e-10 * np.abs(exact).max()


@pytest.mark.parametrize(
    "factory, fragment",
    [
        ("tests.plugins.linear:wrong_shape", "returned shape"),
        ("tests.plugins.linear:diverges", "non-finite"),
        ("tests.plugins.linear:raises", "solver blew up"),
        ("tests.plugins.linear:not_a_model", "must be a positive integer"),
        ("tests.plugins.linear:missing", "no callable"),
        ("tests.plugins.nowhere:make", "cannot import"),
    ],
)
def test_bad_plugins_are_exit_2(tmp_path, factory, fragment):
    cfg = plugin_config(tmp_path, factory=factory)
    result = invoke("optimize", "--config", cfg, "--run-dir", tmp_path / "run")
    assert result.exit_code == 2, result.output
    assert fragment in result.output
    assert "Traceback" not in result.output


def test_inspect_shows_provenance_and_config(tmp_path):
    run_dir = tmp_path / "run"
    assert invoke("optimize", "--config", SMOKE, "--run-dir", run_dir, "--quiet").exit_code == 0
    result = invoke("inspect", run_dir / "nominal.h5")
    assert result.exit_code == 0
    assert "soc/nominal/1" in result.output and "seed 0" in result.output
    assert "resolved config:" in result.output and "ensemble_size: 16" in result.output


def test_inspect_rejects_non_artifacts(tmp_path):
    text = tmp_path / "notes.h5"
    text.write_text("hello")
    result = invoke("inspect", text)
    assert result.exit_code == 2
    assert "notes.h5" in result.output
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as fh:
        fh.attrs["schema"] = "someone/else/1"
    result = invoke("inspect", other)
    assert result.exit_code == 2 and "not a soc artifact" in result.output


def test_internal_error_is_exit_1(monkeypatch, tmp_path):
    import soc_cli.stages.optimize as stage

    def boom(*args, **kwargs):
        raise ZeroDivisionError("oops")

    monkeypatch.setattr(stage, "run", boom)
    result = invoke("optimize", "--config", SMOKE, "--run-dir", tmp_path)
    assert result.exit_code == 1
    assert "internal error" in result.output and "--debug" in result.output


def _example_config(tmp_path, p):
    data = yaml.safe_load(open("configs/example_plugin.yaml"))
    data["horizon"]["steps"] = 60
    data["cost"]["hold_start"] = 3.0
    data["identify"].update(p=p, q=p)
    data["evaluate"].update(runs=50, figures=False)
    return write_config(tmp_path / "example.yaml", data)


def test_example_plugin_from_the_working_directory(tmp_path):
    """examples/ is importable from the repository root although it is not installed."""
    result = invoke("run", "--config", _example_config(tmp_path, 30), "--run-dir", tmp_path / "run", "--quiet")
    assert result.exit_code == 0, result.output
    rom = read_artifact(tmp_path / "run" / "rom.h5", "rom")
    assert rom.attrs["markov_rel_error"] < 1e-3


def test_a_rom_that_misses_its_experiments_is_refused(tmp_path):
    """A Hankel window shorter than the transport delay gives a useless ROM: exit 2, with a hint."""
    run_dir = tmp_path / "run"
    result = invoke("run", "--config", _example_config(tmp_path, 5), "--run-dir", run_dir, "--quiet")
    assert result.exit_code == 2, result.output
    assert "identify.p" in result.output and "max_markov_error" in result.output
    assert not (run_dir / "rom.h5").exists()


def test_a_batch_larger_than_memory_is_refused_before_work(tmp_path):
    data = yaml.safe_load(open(SMOKE))
    data["evaluate"]["batch_size"] = 10**12
    cfg = write_config(tmp_path / "big.yaml", data)
    result = invoke("run", "--config", cfg, "--run-dir", tmp_path / "run")
    assert result.exit_code == 2
    assert "evaluate.batch_size" in result.output and "GiB" in result.output
    assert not (tmp_path / "run" / "nominal.h5").exists()


def test_report_redraws_from_artifacts(tmp_path):
    run_dir = tmp_path / "run"
    assert invoke("run", "--config", SMOKE, "--run-dir", run_dir, "--quiet").exit_code == 0
    (run_dir / "report.md").unlink()
    result = invoke("report", run_dir)
    assert result.exit_code == 0, result.output
    assert (run_dir / "report.md").is_file() and "figures" in result.output
    missing = invoke("report", tmp_path / "nowhere")
    assert missing.exit_code == 2 and "nowhere" in missing.output
