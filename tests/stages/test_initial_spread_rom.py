"""The ROM's image of the initial spread (``noise.initial_cov: model``): identify measures the
outputs' response to the spread's r directions and TV-ERA realizes them as always-past Hankel
columns, so that the ROM filter starts with ``P_0 = T T'``. Truth: a linear chain with known
A, C, F (tests/plugins/linear.py): the ROM's ``C_k Phi(k, 0) T T' Phi' C_k'`` against the exact
``C A^k F F' A^k' C'``."""

import numpy as np

from soc_cli import load_artifact
from soc_cli.numerics.identification.markov import impulse_experiments, initial_experiments
from soc_cli.numerics.identification.tvera import tvera
from tests.clirun import invoke, write_yaml
from tests.plugins.linear import spread_chain


def _output_covariances(A, C, T, steps):
    """``C_k Phi(k, 0) T T' Phi(k, 0)' C_k'`` for ``k = 0 .. steps`` (C (steps+1, n_y, r) or (n_y, r))."""
    out, X = [], T.copy()
    for k in range(steps + 1):
        Ck = C[k] if C.ndim == 3 else C
        out.append(Ck @ X @ X.T @ Ck.T)
        if k < steps:
            X = (A[k] if A.ndim == 3 else A) @ X
    return np.array(out)


def test_tvera_realizes_the_initial_spread_response_with_the_inputs_a_and_c():
    m = spread_chain(n=8, n_u=2, n_y=2, spread=2)
    N, p, q = 20, 6, 6
    u = np.zeros((N, 2))
    exp = impulse_experiments(m, m.x0, u, 1.0, N + p - 1)
    g, _, _ = initial_experiments(m, m.x0, u, m.F, 1.0, N + p - 1)
    assert np.allclose(g[0], m.C @ m.F, rtol=1e-12)          # the response at k = 0, before a step
    plain = tvera(exp.markov, N, p, q, rank_tol=1e-10)
    rz = tvera(exp.markov, N, p, q, rank_tol=1e-10, initial=g)
    assert plain.order[0] == 0 and rz.order[0] == 2           # without it, no coordinates at k = 0
    exact = _output_covariances(m.A, m.C, m.F, N)
    rom = _output_covariances(rz.A, rz.C, rz.initial_factor, N)
    assert np.abs(rom - exact).max() <= 1e-10 * np.abs(exact).max()
    # the inputs' Markov parameters are still reproduced by the same A, B, C
    assert np.abs(rz.markov() - exp.markov[: N + 1]).max() <= 1e-10 * np.abs(exp.markov).max()


CONFIG = {
    "model": {"factory": "tests.plugins.linear:spread_chain", "params": {"n": 8, "spread": 2, "spread_std": 0.5}},
    "horizon": {"steps": 12},
    "noise": {"process_cov": 0.01, "measurement_cov": 0.01, "initial_cov": "model"},
    "optimize": {"method": "lbfgsb", "max_iter": 2, "ensemble_size": 6},
    "identify": {"p": 4, "q": 4},
    "evaluate": {"runs": 200, "controllers": ["closed_loop", "oracle"], "figures": False},
}


def test_soc_run_gives_the_rom_filter_the_spread_s_p0(tmp_path):
    result = invoke("run", "--config", write_yaml(tmp_path / "c.yaml", CONFIG), "--run-dir", tmp_path / "r", "--quiet")
    assert result.exit_code == 0, result.output
    rom, gains = load_artifact(tmp_path / "r" / "rom.h5"), load_artifact(tmp_path / "r" / "gains.h5")
    T = np.asarray(rom["initial_factor"])
    A, C = np.asarray(rom["A"]), np.asarray(rom["C"])
    m = spread_chain(n=8, spread=2, spread_std=0.5)
    exact = _output_covariances(m.A, m.C, m.F, 12)
    got = _output_covariances(A, C, T, 12)
    assert np.abs(got - exact).max() <= 1e-8 * np.abs(exact).max()
    P0 = np.asarray(gains["P"])[0]
    assert np.allclose(P0, T @ T.T, rtol=0, atol=1e-14)          # P_0 = T T' (design.initial_cov 0 adds nothing)
    assert rom.attrs["initial_rel_error"] < 1e-8 and rom.attrs["initial_spread_rank"] == 2
    # the filter's first steps: its predicted output covariance under the noise-free spread
    # is the exact one's (C_0 P_0 C_0' = C F F' C')
    assert np.allclose(C[0] @ P0 @ C[0].T, m.C @ m.F @ m.F.T @ m.C.T, rtol=1e-8)


def test_without_the_model_spread_rom_h5_has_no_initial_factor(tmp_path):
    data = {**CONFIG, "noise": {**CONFIG["noise"], "initial_cov": 0.0}}
    cfg = write_yaml(tmp_path / "c.yaml", data)
    for stage in ("optimize", "identify", "design"):
        result = invoke(stage, "--config", cfg, "--run-dir", tmp_path / "r", "--quiet")
        assert result.exit_code == 0, result.output
    assert "initial_factor" not in load_artifact(tmp_path / "r" / "rom.h5").arrays
    assert np.all(np.asarray(load_artifact(tmp_path / "r" / "gains.h5")["P"])[0] == 0.0)   # design.initial_cov 0


def test_switching_to_the_model_spread_reruns_identify(tmp_path):
    """The rom.h5 made without the model spread is stale once the config asks for it (noise
    feeds optimize, whose new nominal.h5 makes identify rerun): the rerun has the image T."""
    data = {**CONFIG, "noise": {**CONFIG["noise"], "initial_cov": 0.0}}
    args = ("--run-dir", tmp_path / "r", "--quiet")
    assert invoke("run", "--config", write_yaml(tmp_path / "c.yaml", data), *args).exit_code == 0
    result = invoke("run", "--config", write_yaml(tmp_path / "c.yaml", CONFIG), *args)
    assert result.exit_code == 0, result.output
    assert "initial_factor" in load_artifact(tmp_path / "r" / "rom.h5").arrays


def test_with_performance_outputs_the_rom_s_z_sees_the_spread_too(tmp_path):
    data = {**CONFIG, "identify": {"p": 4, "q": 4, "performance_outputs": {"kind": "pod", "modes": 4}}}
    result = invoke("run", "--config", write_yaml(tmp_path / "c.yaml", data), "--run-dir", tmp_path / "r", "--quiet")
    assert result.exit_code == 0, result.output
    rom = load_artifact(tmp_path / "r" / "rom.h5")
    T, A, C = (np.asarray(rom[k]) for k in ("initial_factor", "A", "C"))
    U, C_z = np.asarray(rom["pod_basis"]), np.asarray(rom["C_z"])
    m = spread_chain(n=8, spread=2, spread_std=0.5)
    exact_y, got_y = _output_covariances(m.A, m.C, m.F, 12), _output_covariances(A, C, T, 12)
    assert np.abs(got_y - exact_y).max() <= 1e-8 * np.abs(exact_y).max()
    exact_z, got_z = _output_covariances(m.A, U.T, m.F, 12), _output_covariances(A, C_z, T, 12)
    assert np.abs(got_z - exact_z).max() <= 1e-6 * np.abs(exact_z).max()


def test_heat1d_initial_profiles_are_the_slab_s_modes_and_off_by_default(tmp_path):
    from soc_cli import build_model

    assert not hasattr(build_model({"name": "heat1d"}).inner, "initial_spread")
    m = build_model({"name": "heat1d", "params": {"n": 20, "initial_profiles": 2, "initial_profile_std": 3.0}})
    x = np.arange(20) * 0.6 / 20
    F = np.asarray(m.inner.initial_spread())
    assert np.allclose(F, 3.0 * np.stack([np.cos(np.pi * 0.5 * x / 0.6), np.cos(np.pi * 1.5 * x / 0.6)], axis=1))
    data = {**CONFIG, "model": {"name": "heat1d", "params": {"initial_profiles": -1}}}
    result = invoke("optimize", "--config", write_yaml(tmp_path / "bad.yaml", data), "--run-dir", tmp_path / "r")
    assert result.exit_code == 2 and "model.params.initial_profiles: expected a non-negative integer" in result.output


def test_a_full_initial_cov_matrix_keeps_design_initial_cov(tmp_path):
    """A matrix initial_cov factors as n_x columns (no low-rank image to measure): rom.h5 has no
    T and P_0 is design.initial_cov I, as for a scalar."""
    M = (np.eye(8) * 0.2).tolist()
    data = {**CONFIG, "noise": {**CONFIG["noise"], "initial_cov": M}, "design": {"initial_cov": 0.5}}
    cfg = write_yaml(tmp_path / "c.yaml", data)
    for stage in ("optimize", "identify", "design"):
        result = invoke(stage, "--config", cfg, "--run-dir", tmp_path / "r", "--quiet")
        assert result.exit_code == 0, result.output
    assert "initial_factor" not in load_artifact(tmp_path / "r" / "rom.h5").arrays
    P0 = np.asarray(load_artifact(tmp_path / "r" / "gains.h5")["P"])[0]
    assert np.array_equal(P0, 0.5 * np.eye(P0.shape[0]))


def test_design_initial_cov_adds_to_t_t(tmp_path):
    data = {**CONFIG, "design": {"initial_cov": 0.25}}
    cfg = write_yaml(tmp_path / "c.yaml", data)
    for stage in ("optimize", "identify", "design"):
        result = invoke(stage, "--config", cfg, "--run-dir", tmp_path / "r", "--quiet")
        assert result.exit_code == 0, result.output
    T = np.asarray(load_artifact(tmp_path / "r" / "rom.h5")["initial_factor"])
    P0 = np.asarray(load_artifact(tmp_path / "r" / "gains.h5")["P"])[0]
    assert np.allclose(P0, T @ T.T + 0.25 * np.eye(T.shape[0]), rtol=0, atol=1e-14)
