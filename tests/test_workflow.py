"""A new user's workflow through the command line: stale chains, overrides, plugins beside the
config, run directories, --force and --from, model bounds, the artifact reader, registries."""

import json
import uuid

import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from soc_cli import load_artifact, load_config
from soc_cli.cli import cli
from soc_cli.errors import ArtifactError, ConfigError
from soc_cli.facts import STAGES
from tests.clirun import invoke
from tests.tiny import tiny_config




def write(path, data):
    path.write_text(yaml.safe_dump(data))
    return path


def snapshot(run_dir):
    return {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in sorted(run_dir.glob("*.h5"))}


@pytest.fixture()
def tiny_run(tmp_path):
    """A finished tiny pipeline: (config path, run dir)."""
    cfg = write(tmp_path / "tiny.yaml", tiny_config())
    run_dir = tmp_path / "run"
    result = invoke("run", "--config", cfg, "--run-dir", run_dir, "--quiet")
    assert result.exit_code == 0, result.output
    return cfg, run_dir


def edit(cfg_path, section, key, value):
    data = yaml.safe_load(cfg_path.read_text())
    data.setdefault(section, {})[key] = value
    write(cfg_path, data)


# --- staleness is checked along the whole chain ------------------------------------------------

@pytest.mark.parametrize("section, key, value, stale, command", [
    ("cost", "target", 149.0, "nominal.h5", "soc optimize"),
    ("identify", "p", 4, "rom.h5", "soc identify"),
    ("design", "output_weight", 2.0, "gains.h5", "soc design"),
])
def test_every_stage_names_the_first_stale_artifact_of_its_chain(tiny_run, section, key, value, stale, command):
    cfg, run_dir = tiny_run
    edit(cfg, section, key, value)
    before = snapshot(run_dir)
    stage_of = {s.filename: s.name for s in STAGES}
    downstream = [s.name for s in STAGES][[s.name for s in STAGES].index(stage_of[stale]) + 1:]
    for stage in downstream:
        result = invoke(stage, "--config", cfg, "--run-dir", run_dir, "--quiet")
        assert result.exit_code == 2, (stage, result.output)
        message = result.output.strip()
        assert len(message.splitlines()) == 1
        assert stale in message and "stale" in message and f"`{command}`" in message, (stage, message)
        assert section in message or "another" in message
    assert snapshot(run_dir) == before


def test_design_refuses_a_stale_nominal_two_links_up(tiny_run):
    """The user's case: after editing cost.target, design used to write gains.h5 from a stale chain."""
    cfg, run_dir = tiny_run
    edit(cfg, "cost", "target", 151.0)
    result = invoke("design", "--config", cfg, "--run-dir", run_dir)
    assert result.exit_code == 2
    assert "nominal.h5" in result.output and "config section cost changed" in result.output
    assert "`soc optimize`, then `soc identify`" in result.output


# --- command-line overrides ---------------------------------------------------------------------

def test_a_seed_override_is_recorded_and_accepted_downstream(tmp_path):
    cfg = write(tmp_path / "tiny.yaml", tiny_config())
    run_dir = tmp_path / "run"
    assert invoke("optimize", "--config", cfg, "--run-dir", run_dir, "--seed", 5, "--quiet").exit_code == 0
    nominal = load_artifact(run_dir / "nominal.h5")
    assert nominal.attrs["overrides"] == {"optimize.seed": 5} and nominal.attrs["seed"] == 5
    assert yaml.safe_load(nominal.attrs["config_yaml"])["optimize"]["seed"] == 5
    for stage in ("identify", "design", "evaluate"):
        result = invoke(stage, "--config", cfg, "--run-dir", run_dir, "--quiet")
        assert result.exit_code == 0, (stage, result.output)
    # identify and design draw no random numbers: they carry the seed of the nominal they used
    assert load_artifact(run_dir / "rom.h5").attrs["seed"] == 5
    assert load_artifact(run_dir / "gains.h5").attrs["seed"] == 5
    shown = invoke("inspect", run_dir / "nominal.h5", "--no-config-yaml").output
    assert "optimize.seed" in shown and "seed -1" not in shown

    # soc run keeps it and says so; --from optimize remakes it from the config
    result = invoke("run", "--config", cfg, "--run-dir", run_dir, "--quiet")
    assert result.exit_code == 0
    first = result.output.splitlines()[0]
    assert first.startswith("optimize: fresh, skipped") and "optimize.seed = 5" in first
    result = invoke("run", "--config", cfg, "--run-dir", run_dir, "--quiet", "--from", "optimize")
    assert result.exit_code == 0 and "skipped" not in result.output
    nominal = load_artifact(run_dir / "nominal.h5")
    assert "overrides" not in nominal.attrs or nominal.attrs["overrides"] == {}
    assert nominal.attrs["seed"] == 0


def test_an_override_made_artifact_is_stale_once_the_config_changes(tmp_path):
    cfg = write(tmp_path / "tiny.yaml", tiny_config())
    run_dir = tmp_path / "run"
    assert invoke("optimize", "--config", cfg, "--run-dir", run_dir, "--seed", 5, "--quiet").exit_code == 0
    edit(cfg, "optimize", "ensemble_size", 7)
    result = invoke("identify", "--config", cfg, "--run-dir", run_dir, "--quiet")
    assert result.exit_code == 2 and "nominal.h5" in result.output and "optimize" in result.output


def test_with_overrides_validates_and_remembers():
    cfg = load_config("configs/heat1d_smoke.yaml")
    changed = cfg.with_overrides({"optimize.seed": 3}, evaluate__runs=100)
    assert changed.optimize.seed == 3 and changed.evaluate.runs == 100
    assert changed.overrides == {"optimize.seed": 3, "evaluate.runs": 100}
    assert changed.base_dir == cfg.base_dir
    with pytest.raises(ConfigError, match="evaluate.runs"):
        cfg.with_overrides({"evaluate.runs": -1})
    with pytest.raises(ConfigError, match="section.key"):
        cfg.with_overrides({"runs": 3})


# --- checks that need no artifact come first ----------------------------------------------------

def test_a_bad_value_is_named_before_stale_artifacts(tiny_run):
    cfg, run_dir = tiny_run
    edit(cfg, "cost", "target", 149.0)          # nominal.h5 is now stale as well
    edit(cfg, "noise", "measurement_cov", -1.0)
    before = snapshot(run_dir)
    for stage in ("optimize", "identify", "design", "evaluate", "run"):
        result = invoke(stage, "--config", cfg, "--run-dir", run_dir, "--quiet")
        assert result.exit_code == 2
        assert "noise.measurement_cov" in result.output and "stale" not in result.output, (stage, result.output)
    assert snapshot(run_dir) == before


# --- run directories ------------------------------------------------------------------------------

def test_a_missing_run_directory_is_named_and_not_created(tmp_path):
    cfg = write(tmp_path / "tiny.yaml", tiny_config())
    missing = tmp_path / "no" / "such"
    for stage in ("identify", "design", "evaluate"):
        result = invoke(stage, "--config", cfg, "--run-dir", missing)
        assert result.exit_code == 2
        assert "does not exist" in result.output and str(missing) in result.output
        assert "soc optimize" in result.output
    assert not (tmp_path / "no").exists()


PLUGIN = """
import numpy as np


class Chain:
    \"\"\"x_{k+1} = a x_k + b u_k on a few states, one input, one sensor.\"\"\"

    def __init__(self, n=4, fail_at=None, lower=None, upper=None):
        self.n_x, self.n_u, self.n_y, self.dt = n, 1, 1, 0.1
        self.fail_at = fail_at
        if lower is not None:
            self.u_lower = np.full(1, float(lower))
        if upper is not None:
            self.u_upper = np.full(1, float(upper))

    def initial_state(self):
        return np.zeros(self.n_x)

    def step(self, x, u, k):
        if self.fail_at is not None and k == self.fail_at:
            raise RuntimeError("solver diverged")
        out = 0.9 * x
        out[:, 0] += 0.5 * u[:, 0]
        out[:, 1:] += 0.1 * x[:, :-1]
        return out

    def observe(self, x):
        return x[:, :1] + x[:, -1:]


def make(**params):
    return Chain(**params)
"""


def plugin_config(directory, factory, **params):
    data = {
        "model": {"factory": factory, "params": params},
        "horizon": {"steps": 12},
        "noise": {"process_cov": 0.01, "measurement_cov": 0.01},
        "cost": {"target": 1.0},
        "optimize": {"max_iter": 3, "ensemble_size": 6},
        "identify": {"p": 3, "q": 3},
        "evaluate": {"runs": 50, "figures": False},
    }
    return write(directory / "plugin.yaml", data)


def test_a_failed_optimize_leaves_no_new_directory(tmp_path, monkeypatch):
    name = f"chain_{uuid.uuid4().hex[:8]}"
    (tmp_path / f"{name}.py").write_text(PLUGIN)
    cfg = plugin_config(tmp_path, f"{name}:make", fail_at=3)
    run_dir = tmp_path / "fresh" / "run"
    result = invoke("optimize", "--config", cfg, "--run-dir", run_dir)
    assert result.exit_code == 2 and "solver diverged" in result.output and "k=3" in result.output
    assert not (tmp_path / "fresh").exists()


# --- plugins beside the config --------------------------------------------------------------------

def test_a_plugin_module_beside_the_config_works_from_another_directory(tmp_path, monkeypatch):
    name = f"chain_{uuid.uuid4().hex[:8]}"
    conf = tmp_path / "experiment"
    conf.mkdir()
    (conf / f"{name}.py").write_text(PLUGIN)
    cfg = plugin_config(conf, f"{name}:make")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    result = invoke("run", "--config", cfg, "--run-dir", tmp_path / "run", "--quiet")
    assert result.exit_code == 0, result.output
    assert (tmp_path / "run" / "summary.json").is_file()


def test_a_missing_plugin_says_where_it_looked(tmp_path, monkeypatch):
    conf = tmp_path / "experiment"
    conf.mkdir()
    cfg = plugin_config(conf, "no_such_plugin_module:make")
    monkeypatch.chdir(tmp_path)
    result = invoke("optimize", "--config", cfg, "--run-dir", tmp_path / "run")
    assert result.exit_code == 2
    assert "no_such_plugin_module" in result.output
    assert str(conf) in result.output and str(tmp_path) in result.output
    assert not (tmp_path / "run").exists()


def test_a_file_path_factory_relative_to_the_config(tmp_path, monkeypatch):
    conf = tmp_path / "experiment"
    (conf / "plugins").mkdir(parents=True)
    (conf / "plugins" / "chain.py").write_text(PLUGIN)
    cfg = plugin_config(conf, "plugins/chain.py:make")
    monkeypatch.chdir(tmp_path)
    result = invoke("optimize", "--config", cfg, "--run-dir", tmp_path / "run", "--quiet")
    assert result.exit_code == 0, result.output


# --- model bounds ---------------------------------------------------------------------------------

def test_model_bounds_apply_beneath_the_cost_section(tmp_path):
    (tmp_path / "chain.py").write_text(PLUGIN)
    # the target 1.0 wants u ~ 0.2 for ever; an upper bound of 0.05 must bind
    cfg = plugin_config(tmp_path, "chain.py:make", lower=0.0, upper=0.05)
    data = yaml.safe_load(cfg.read_text())
    run_dir = tmp_path / "run"
    assert invoke("optimize", "--config", cfg, "--run-dir", run_dir, "--quiet").exit_code == 0
    nominal = load_artifact(run_dir / "nominal.h5")
    u = nominal["u"]
    assert u.max() <= 0.05 + 1e-12 and u.min() >= 0.0 and np.isclose(u.max(), 0.05)
    resolved = json.loads(nominal["cost_resolved"])
    assert resolved["u_lower"] == [0.0] and resolved["u_upper"] == [0.05]
    # the cost section overrides the model's bounds
    data["cost"]["u_upper"] = 0.1
    write(cfg, data)
    assert invoke("optimize", "--config", cfg, "--run-dir", run_dir, "--quiet").exit_code == 0
    u = load_artifact(run_dir / "nominal.h5")["u"]
    assert 0.05 < u.max() <= 0.1 + 1e-12


# --- --force and --from ----------------------------------------------------------------------------

def test_force_goes_on_past_a_stale_upstream_and_records_it(tiny_run):
    cfg, run_dir = tiny_run
    edit(cfg, "cost", "target", 149.0)
    result = CliRunner().invoke(cli, ["identify", "--config", str(cfg), "--run-dir", str(run_dir), "--force"])
    assert result.exit_code == 0, result.output
    assert "warning" in result.output and "nominal.h5" in result.output and "stale" in result.output
    rom = load_artifact(run_dir / "rom.h5")
    assert len(rom.attrs["forced"]) == 1 and "nominal.h5" in rom.attrs["forced"][0]
    # a missing artifact is refused even with --force
    (run_dir / "nominal.h5").unlink()
    result = invoke("design", "--config", cfg, "--run-dir", run_dir, "--force")
    assert result.exit_code == 2 and "not found" in result.output


def test_run_force_reruns_every_stage(tiny_run):
    cfg, run_dir = tiny_run
    before = snapshot(run_dir)
    result = invoke("run", "--config", cfg, "--run-dir", run_dir, "--quiet")
    assert result.output.count("fresh, skipped") == 4
    result = invoke("run", "--config", cfg, "--run-dir", run_dir, "--quiet", "--force")
    assert result.exit_code == 0 and "skipped" not in result.output
    after = snapshot(run_dir)
    assert all(after[name][0] != before[name][0] for name in before)   # every file rewritten


def test_run_from_reruns_that_stage_and_those_after(tiny_run):
    cfg, run_dir = tiny_run
    before = snapshot(run_dir)
    result = invoke("run", "--config", cfg, "--run-dir", run_dir, "--quiet", "--from", "design")
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    assert lines[0].startswith("optimize: fresh, skipped") and lines[1].startswith("identify: fresh, skipped")
    after = snapshot(run_dir)
    assert after["nominal.h5"] == before["nominal.h5"] and after["rom.h5"] == before["rom.h5"]
    assert after["gains.h5"][0] != before["gains.h5"][0] and after["evaluation.h5"][0] != before["evaluation.h5"][0]
    # a stale stage before --from is refused
    edit(cfg, "cost", "target", 149.0)
    result = invoke("run", "--config", cfg, "--run-dir", run_dir, "--quiet", "--from", "identify")
    assert result.exit_code == 2 and "nominal.h5" in result.output and "stale" in result.output
    result = invoke("run", "--config", cfg, "--run-dir", run_dir, "--from", "nowhere")
    assert result.exit_code == 2 and "--from" in result.output


# --- the oracle's progress and timing ---------------------------------------------------------------

def test_the_oracle_linearization_reports_progress_and_time(tiny_run):
    cfg, run_dir = tiny_run
    result = CliRunner().invoke(cli, ["evaluate", "--config", str(cfg), "--run-dir", str(run_dir)])
    assert result.exit_code == 0
    assert "oracle_linearization" in result.output
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["timing_s"]["oracle_linearization"] > 0
    assert all(m["seconds"] >= 0 for m in summary["controllers"].values())


# --- the artifact reader ----------------------------------------------------------------------------

def test_load_artifact_gives_arrays_and_attributes_by_name(tiny_run):
    cfg, run_dir = tiny_run
    nominal = load_artifact(run_dir / "nominal.h5")
    assert nominal.kind == "nominal"
    assert nominal["u"].shape == (16, 5) and nominal["x"].shape == (17, 10)
    assert nominal["cost"] == nominal.attrs["cost"] and nominal["method"] == "lbfgsb"
    assert "u" in nominal and "cost" in nominal and "nothing" not in nominal
    assert {"u", "x", "cost", "schema"} <= set(nominal.keys())
    with pytest.raises(KeyError, match="nothing"):
        nominal["nothing"]
    evaluation = load_artifact(run_dir / "evaluation.h5")
    assert evaluation["closed_loop"]["cost"].shape == (50,)
    (run_dir / "other.txt").write_text("not hdf5")
    with pytest.raises(ArtifactError, match="other.txt"):
        load_artifact(run_dir / "other.txt")


# --- registries: a new optimizer or controller is its code plus one entry -------------------------

def test_a_toy_optimizer_is_one_registry_entry(tmp_path, monkeypatch):
    from soc_cli.numerics.planning import optimize as opt
    from soc_cli.stages import run_optimize

    def constant(obj, z0, settings, progress):
        """Try a few constant controls; keep the best (a scalar-objective method)."""
        best = None
        for value in np.linspace(0.0, 5.0, 6):
            z = np.full_like(z0, value)
            J, _ = obj.value_and_grad(z)
            if best is None or J < best[0]:
                best = (J, z)
        J, z = best
        return opt.OptimizeResult(z, J, 6, True, "scanned", np.array([J]), np.array([obj.model_steps]))

    monkeypatch.setitem(opt.OPTIMIZERS, "toy_scan", opt.OptimizerSpec(
        run=constant, objective=opt.Objective, knot_spacing=5, memory_bytes=lambda P, N, n_x, n_u: 0,
        auto_rank=None, summary="a toy"))
    cfg = load_config(write(tmp_path / "tiny.yaml", tiny_config(optimize={"method": "toy_scan"})))
    result = run_optimize(cfg, tmp_path / "run")
    nominal = load_artifact(result.path)
    assert nominal["method"] == "toy_scan" and nominal["message"] == "scanned"
    assert nominal["knot_spacing"] == 5
    assert np.ptp(nominal["u"]) == 0.0      # a constant control, as the toy returns


def test_a_toy_controller_is_one_registry_entry(tiny_run, monkeypatch):
    from soc_cli.numerics.control import controllers as ctl
    from soc_cli.stages import run_evaluate

    class Proportional:
        def __init__(self, gain, n_u):
            self.gain, self.n_u = gain, n_u

        def reset(self, runs):
            self.dy = np.zeros((runs, 1))

        def control(self, k):
            return -self.gain * np.repeat(self.dy.mean(axis=1, keepdims=True), self.n_u, axis=1)

        def update(self, k, du, dy_next):
            self.dy = dy_next

    monkeypatch.setitem(ctl.CONTROLLERS, "toy_p", ctl.ControllerSpec(
        build=lambda inp: (Proportional(0.5, inp.nominal.n_u), 0), label="toy proportional",
        summary="a toy"))
    cfg_path, run_dir = tiny_run
    cfg = load_config(cfg_path).with_overrides({"evaluate.controllers": ["closed_loop", "toy_p"]})
    run_evaluate(cfg, run_dir)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert set(summary["controllers"]) == {"closed_loop", "toy_p"}
    labels = json.loads(load_artifact(run_dir / "evaluation.h5")["controller_labels"])
    assert labels["toy_p"] == "toy proportional"


@pytest.mark.parametrize("key, value, fragment", [
    ("optimize.method", "gauss_newtn", "did you mean 'gauss_newton'"),
    ("evaluate.controllers", ["closed_lop"], "did you mean 'closed_loop'"),
])
def test_an_unknown_registry_name_is_refused_at_load(key, value, fragment):
    section, name = key.split(".")
    with pytest.raises(ConfigError, match=fragment):
        from soc_cli.config import config_from_dict
        config_from_dict({section: {name: value}})


def test_progress_reaches_a_callback_from_the_api(tmp_path):
    from soc_cli import Progress
    from soc_cli.stages import run_optimize

    seen = []
    cfg = load_config(write(tmp_path / "tiny.yaml", tiny_config()))
    result = run_optimize(cfg, tmp_path / "run", progress=Progress(enabled=False, callback=lambda *a: seen.append(a)))
    assert result.path.is_file() and result.seconds > 0 and "optimize:" in result.summary
    assert seen and all(task == "optimize" for task, *_ in seen)
    assert seen[-1][1] == cfg.optimize.max_iter == seen[-1][2]


def test_rom_records_the_lags_it_measured(tmp_path):
    """tiny: p = q = 3, N = 16 <= 4 (p + q): auto measures every lag; an integer limits them."""
    cfg = write(tmp_path / "tiny.yaml", tiny_config())
    run_dir = tmp_path / "run"
    assert invoke("run", "--config", cfg, "--run-dir", run_dir, "--quiet").exit_code == 0
    rom = load_artifact(run_dir / "rom.h5")
    K = 16 + 3 - 1
    assert rom["max_lag"] == K - 1 and rom["max_lag_setting"] == "auto"
    edit(cfg, "identify", "max_lag", 5)
    result = invoke("run", "--config", cfg, "--run-dir", run_dir, "--quiet")
    assert result.exit_code == 0 and "lags <= 5" in result.output
    rom = load_artifact(run_dir / "rom.h5")
    lag = np.arange(17)[:, None] - np.arange(16)[None, :] - 1
    assert rom["max_lag"] == 5 and not np.any(rom["markov"][lag > 5]) and np.all(np.any(rom["markov"][(lag >= 0) & (lag <= 5)] != 0, axis=(1, 2)))


def test_artifacts_record_the_environment_that_made_them(tiny_run):
    import numpy
    from soc_cli.models import tridiag

    cfg, run_dir = tiny_run
    for name in ("nominal.h5", "rom.h5", "gains.h5", "evaluation.h5"):
        env = load_artifact(run_dir / name).attrs["environment"]
        assert env["numpy"] == numpy.__version__ and env["soc_kernel"] == tridiag.kernel()
    shown = invoke("inspect", run_dir / "rom.h5", "--no-config-yaml").output
    assert "environment:" in shown and "soc_kernel" in shown
