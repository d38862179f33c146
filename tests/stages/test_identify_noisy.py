"""identify from noisy experiments, from recorded data, and with the Hankel window chosen
automatically, through the CLI where a user meets them."""

import json

import numpy as np
import pytest

from soc_cli import build_model, load_artifact, load_config
from soc_cli.config import Config, section_hash
from tests.clirun import invoke, stderr_of, write_yaml
from tests.plugins.linear import LinearChain

N = 20


def chain_config(tmp_path, name="cfg.yaml", **identify):
    data = {
        "model": {"factory": "tests.plugins.linear:make_model", "params": {"n": 4, "decay": 0.5}},
        "horizon": {"steps": N},
        "noise": {"process_cov": 0.01, "measurement_cov": 0.01, "initial_cov": 0.01},
        "optimize": {"max_iter": 2, "ensemble_size": 8},
        "identify": {"impulse": 0.2, "p": 3, "q": 3, **identify},
        "evaluate": {"runs": 300, "controllers": ["closed_loop", "open_loop"], "figures": False},
    }
    return write_yaml(tmp_path / name, data)


def exact_markov(lin, K, n_cols):
    h = np.zeros((K + 1, n_cols, lin.n_y, lin.n_u))
    for k in range(K + 1):
        for j in range(min(k, n_cols)):
            h[k, j] = lin.C @ np.linalg.matrix_power(lin.A, k - 1 - j) @ lin.B
    return h


@pytest.fixture(scope="module")
def nominal_dir(tmp_path_factory):
    """A run directory with the chain's nominal.h5."""
    tmp = tmp_path_factory.mktemp("noisy")
    cfg = chain_config(tmp)
    result = invoke("optimize", "--config", cfg, "--run-dir", tmp / "run", "--quiet")
    assert result.exit_code == 0, result.output
    return tmp


def copy_run(nominal_dir, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "nominal.h5").write_bytes((nominal_dir / "run" / "nominal.h5").read_bytes())
    return run


def test_default_settings_hash_as_before():
    # the identify section's hash of the defaults, as made by the code before the new keys
    assert section_hash(Config(), "identify") == "aa6f898d038ae0b74263c1d673cb6e1a631b79323ef61f61477e87ca2a8c1dff"
    assert "experiments" not in Config().resolved()["identify"]


def test_random_experiments_with_a_tolerance_report_what_the_noise_costs(nominal_dir, tmp_path):
    run = copy_run(nominal_dir, tmp_path)
    cfg = chain_config(tmp_path, experiments="random", experiment_noise=True, max_lag=8, markov_tolerance=0.2,
                       max_model_steps=200_000, experiment_seed=3)
    result = invoke("identify", "--config", cfg, "--run-dir", run)
    assert result.exit_code == 0, stderr_of(result)
    line = result.output
    assert "random-input experiments" in line and "markov_tolerance 0.2 met" in line and "noise floor" in line
    rom = load_artifact(run / "rom.h5")
    assert rom["markov_std"].shape == rom["markov"].shape
    assert rom["experiments"] == "random" and rom["experiment_noise"] and rom["experiment_seed"] == 3
    M = int(rom["experiment_count"])
    assert f"{M} random-input experiments" in line and rom["pilot_count"] < M
    assert rom["markov_rel_std"] <= 0.2 and rom["noise_floor"] > rom["roundoff_floor"]
    assert rom["order_supported"] == int(rom["order"].max())
    # the 1/sqrt(M) law: the relative standard error times sqrt(M) is what the pilot's was
    assert rom["markov_rel_std"] * np.sqrt(M) == pytest.approx(rom["pilot_rel_std"] * np.sqrt(rom["pilot_count"]),
                                                                rel=0.3)
    assert rom["markov_rel_std"] > 0.2 * np.sqrt(M / (M + 64)) * 0.9     # not many more than needed
    # against the truth: the exact Markov parameters of the chain lie within the standard errors
    lin = LinearChain(n=4, decay=0.5)
    h = exact_markov(lin, N, N)
    est = rom["markov_std"] > 0
    z = ((rom["markov"] - h) / np.where(est, rom["markov_std"], 1))[est]
    assert np.mean(np.abs(z) <= 3) > 0.99
    # reproducible: the same seed, the same bits
    again = tmp_path / "again"
    again.mkdir()
    (again / "nominal.h5").write_bytes((run / "nominal.h5").read_bytes())
    assert invoke("identify", "--config", cfg, "--run-dir", again, "--quiet").exit_code == 0
    assert np.array_equal(load_artifact(again / "rom.h5")["markov"], rom["markov"])


def test_the_noise_section_feeds_identify_only_with_experiment_noise(tmp_path):
    base = load_config(chain_config(tmp_path, "a.yaml", experiments="random", experiment_noise=True))
    louder = base.with_overrides({"noise.measurement_cov": 0.5})
    assert section_hash(base, "identify") != section_hash(louder, "identify")
    quiet = load_config(chain_config(tmp_path, "b.yaml", experiments="random"))
    assert section_hash(quiet, "identify") == section_hash(quiet.with_overrides({"noise.measurement_cov": 0.5}),
                                                           "identify")


def record(model, u, M, T, impulse, W_sqrt, V_sqrt, P0_std, seed):
    """Noisy random-input records of the tool's own simulator, deviations from the noise-free
    nominal (held at u[N-1] past the horizon): du (M, T, n_u), dy (M, T+1, n_y). Every record
    starts from its own unknown initial deviation."""
    rng = np.random.default_rng(seed)
    n_u = u.shape[1]
    u_ext = np.concatenate([u, np.repeat(u[-1:], T - u.shape[0], axis=0)])
    xbar = model.initial_state()[None]
    ybar = [model.observe(xbar)[0]]
    for k in range(T):
        xbar = model.step(xbar, u_ext[k][None], k)
        ybar.append(model.observe(xbar)[0])
    ybar = np.array(ybar)
    du = impulse * rng.choice([-1.0, 1.0], size=(M, T, n_u))
    x = model.initial_state()[None] + P0_std * rng.standard_normal((M, model.n_x))
    dy = np.empty((M, T + 1, model.n_y))
    dy[:, 0] = model.observe(x) + rng.standard_normal((M, model.n_y)) @ V_sqrt.T - ybar[0]
    for k in range(T):
        x = model.step(x, u_ext[k] + du[:, k] + rng.standard_normal((M, n_u)) @ W_sqrt.T, k)
        dy[:, k + 1] = model.observe(x) + rng.standard_normal((M, model.n_y)) @ V_sqrt.T - ybar[k + 1]
    return du, dy


def test_identify_from_recorded_data_matches_the_exact_markov_parameters_and_the_closed_loop(
        nominal_dir, tmp_path, monkeypatch):
    cfg_path = chain_config(tmp_path, max_lag=8)
    cfg = load_config(cfg_path)
    model = build_model(cfg.model, base_dir=cfg.base_dir)
    run = copy_run(nominal_dir, tmp_path)
    u = load_artifact(run / "nominal.h5")["u"]
    T = N + 2                                  # outputs up to N + p - 1: the last Hankel matrices complete
    du, dy = record(model, u, 2000, T, 0.2, 0.1 * np.eye(2), 0.1 * np.eye(2), 0.1, seed=11)
    data = tmp_path / "records.npz"
    np.savez(data, du=du, dy=dy)

    # the simulator hidden: any step is a failure
    def hidden(self, x, u, k):
        raise AssertionError("identify --data stepped the model")

    monkeypatch.setattr(LinearChain, "step", hidden)
    result = invoke("identify", "--config", cfg_path, "--run-dir", run, "--data", data)
    monkeypatch.undo()
    assert result.exit_code == 0, stderr_of(result)
    assert "2000 records of records.npz" in result.output
    rom = load_artifact(run / "rom.h5")
    import hashlib

    assert rom["data_sha256"] == hashlib.sha256(data.read_bytes()).hexdigest()
    assert rom["model_steps"] == 0 and rom["experiments"] == "data"
    lin = LinearChain(n=4, decay=0.5)
    h = exact_markov(lin, N, N)
    est = rom["markov_std"] > 0
    z = ((rom["markov"] - h) / np.where(est, rom["markov_std"], 1))[est]
    assert est.sum() > 300 and np.mean(np.abs(z) <= 3) >= 0.99, np.abs(z).max()
    assert 0.8 < np.sqrt(np.mean(z ** 2)) < 1.2

    # the pipeline's closed loop against the one identified from the simulator (impulse experiments)
    def closed_loop(run_dir):
        for stage in ("design", "evaluate"):
            res = invoke(stage, "--config", cfg_path, "--run-dir", run_dir, "--quiet")
            assert res.exit_code == 0, stderr_of(res)
        return json.loads((run_dir / "summary.json").read_text())["controllers"]["closed_loop"]["expected_cost"]

    from_data = closed_loop(run)
    sim = tmp_path / "sim"
    sim.mkdir()
    (sim / "nominal.h5").write_bytes((run / "nominal.h5").read_bytes())
    assert invoke("identify", "--config", cfg_path, "--run-dir", sim, "--quiet").exit_code == 0
    from_sim = closed_loop(sim)
    assert abs(from_data - from_sim) <= 0.02 * from_sim, (from_data, from_sim)


@pytest.mark.parametrize("identify, fragment", [
    ({"experiments": "random", "performance_outputs": {"kind": "pod", "modes": 2}},
     "identify.performance_outputs: needs identify.experiments: impulse"),
    ({"experiment_noise": True}, "identify.experiment_noise: applies to identify.experiments: random only"),
    ({"experiments": "random", "experiment_count": 10, "max_lag": 8},
     "identify.experiment_count: 10 experiments for 19 unknowns"),
    ({"p": "sometimes"}, "identify.p"),
])
def test_settings_that_cannot_work_are_refused_in_one_line(nominal_dir, tmp_path, identify, fragment):
    run = copy_run(nominal_dir, tmp_path)
    result = invoke("identify", "--config", chain_config(tmp_path, **identify), "--run-dir", run)
    assert result.exit_code == 2
    err = stderr_of(result).strip()
    assert fragment in err and len(err.splitlines()) == 1 and "Traceback" not in err
    assert not (run / "rom.h5").exists()


@pytest.mark.parametrize("content, fragment", [
    (None, "no such data file"),
    ({"du": np.zeros((5, N, 2))}, "dataset dy missing"),
    ({"du": np.zeros((5, N, 3)), "dy": np.zeros((5, N + 1, 2))}, "du has shape (5, 20, 3)"),
    ({"du": np.zeros((5, N, 2)), "dy": np.zeros((5, N, 2))}, "dy has shape (5, 20, 2)"),
    ({"du": np.zeros((5, N, 2)), "dy": np.zeros((5, N + 1, 2))}, "5 records for 19 unknowns"),
])
def test_bad_data_files_are_refused_in_one_line(nominal_dir, tmp_path, content, fragment):
    run = copy_run(nominal_dir, tmp_path)
    data = tmp_path / "records.npz"
    if content is not None:
        np.savez(data, **content)
    result = invoke("identify", "--config", chain_config(tmp_path, max_lag=8), "--run-dir", run, "--data", data)
    assert result.exit_code == 2
    err = stderr_of(result).strip()
    assert fragment in err and len(err.splitlines()) == 1, err
    assert not (run / "rom.h5").exists()


def test_p_q_auto_on_the_example_plugin_passes_identify_without_hand_tuning(tmp_path):
    import yaml

    from soc_cli.config import load_config as _load

    cfg = yaml.safe_load(open("configs/example_plugin.yaml"))
    cfg["identify"].update({"p": "auto", "q": "auto"})
    cfg["optimize"]["max_iter"] = 3
    path = write_yaml(tmp_path / "example_auto.yaml", cfg)
    # the factory module lives beside configs/: run from the repository root
    assert _load(path).identify.p == "auto"
    run = tmp_path / "run"
    assert invoke("optimize", "--config", path, "--run-dir", run, "--quiet").exit_code == 0
    hand = dict(cfg, identify={**cfg["identify"], "p": 10, "q": 10})
    refused = invoke("identify", "--config", write_yaml(tmp_path / "hand.yaml", hand), "--run-dir", run, "--force")
    assert refused.exit_code == 2 and "misses the experiments' Markov parameters" in stderr_of(refused)
    result = invoke("identify", "--config", path, "--run-dir", run)
    assert result.exit_code == 0, stderr_of(result)
    rom = load_artifact(run / "rom.h5")
    assert rom["p_setting"] == "auto" and 10 < rom["p"] <= 60 and rom["q"] == rom["p"]
    assert rom["window_held_out_error"] <= rom["window_target"] and f"p = {rom['p']}" in rom["window_reason"]
    assert rom["markov_rel_error"] < 1e-3


def test_hdf5_and_npz_records_give_the_same_rom(nominal_dir, tmp_path):
    import h5py

    rng = np.random.default_rng(2)
    du = 0.2 * rng.choice([-1.0, 1.0], size=(100, N + 2, 2))
    dy = 0.01 * rng.standard_normal((100, N + 3, 2))
    dy[:, 1:] += du                                   # h_{k,k-1} = I, nothing else
    np.savez(tmp_path / "r.npz", du=du, dy=dy)
    with h5py.File(tmp_path / "r.h5", "w") as fh:
        fh["du"], fh["dy"] = du, dy
    roms = []
    for name in ("r.npz", "r.h5"):
        run = tmp_path / name.replace(".", "_")
        run.mkdir()
        (run / "nominal.h5").write_bytes((nominal_dir / "run" / "nominal.h5").read_bytes())
        result = invoke("identify", "--config", chain_config(tmp_path, max_lag=8, max_markov_error=None),
                        "--run-dir", run, "--data", tmp_path / name, "--quiet")
        assert result.exit_code == 0, stderr_of(result)
        roms.append(load_artifact(run / "rom.h5"))
    assert np.array_equal(roms[0]["markov"], roms[1]["markov"])
    assert np.array_equal(roms[0]["markov_std"], roms[1]["markov_std"])
    assert roms[0]["data_sha256"] != roms[1]["data_sha256"]


@pytest.mark.slow
def test_p_q_auto_on_the_paper_config_chooses_at_most_15_and_the_same_closed_loop(tmp_path):
    """Slow (~3 min): the paper's identify, design and evaluate with p = q = 15 and with auto."""
    from soc_cli.stages import run_pipeline

    cfg = load_config("configs/heat1d_paper.yaml").with_overrides({"evaluate.controllers": ["closed_loop"]})
    hand = tmp_path / "hand"
    run_pipeline(cfg, hand)
    auto = tmp_path / "auto"
    auto.mkdir()
    (auto / "nominal.h5").write_bytes((hand / "nominal.h5").read_bytes())
    auto_cfg = cfg.with_overrides({"identify.p": "auto", "identify.q": "auto"})
    run_pipeline(auto_cfg, auto)
    rom = load_artifact(auto / "rom.h5")
    assert rom["p"] <= 15 and rom["q"] <= 15 and rom["p_setting"] == "auto"
    cost = [json.loads((d / "summary.json").read_text())["controllers"]["closed_loop"]["expected_cost"]
            for d in (hand, auto)]
    assert abs(cost[1] - cost[0]) <= 0.005 * cost[0], cost
