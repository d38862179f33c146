"""Performance outputs (identify.performance_outputs) and the task weight schedule
(design.weight_schedule) through the stages: what rom.h5 and gains.h5 hold, against formulas
computed here from the artifacts and the config, and the default path unchanged."""

import shutil

import numpy as np
import pytest

from soc_cli import load_artifact
from soc_cli.config import config_from_dict
from soc_cli.errors import ConfigError
from soc_cli.models import CheckedModel
from soc_cli.models.heat1d import Heat1D
from soc_cli.numerics.control.lqg import kalman_gains, lqr_gains
from soc_cli.numerics.identification.markov import impulse_experiments
from soc_cli.numerics.identification.tvera import markov_rel_error, roundoff_floor, tvera
from soc_cli.numerics.linear import rom_markov
from soc_cli.stages import run_design, run_identify, run_optimize
from tests.tiny import tiny_config

MODES = 4
N, DT, HOLD = 16, 0.25, 2.0          # tiny_config's horizon, heat1d's dt, its cost.hold_start
N_X = 10


def _w():
    """The task's state weight w_k of heat1d's default cost: 0.01 before hold_start, 1 after."""
    return np.where(np.arange(N + 1) * DT >= HOLD - 1e-12, 1.0, 0.01)


def _cfg(identify=None, design=None):
    return config_from_dict(tiny_config(identify=identify or {}, design=design or {}))


# Explicit unit weights (the settings that are not about the task's defaults).
UNIT = {"output_weight": 1.0, "terminal_weight": 1.0, "control_weight": 1.0}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """One nominal, then identify + design under four settings: {name: (cfg, run dir)}."""
    root = tmp_path_factory.mktemp("perf")
    settings = {
        "plain": _cfg(),
        "task": _cfg(design={**UNIT, "weight_schedule": "task"}),
        "pod": _cfg(identify={"performance_outputs": {"kind": "pod", "modes": MODES}}),
        "pod_task": _cfg(identify={"performance_outputs": {"kind": "pod", "modes": MODES}},
                         design={**UNIT, "weight_schedule": "task"}),
    }
    run_optimize(settings["plain"], root / "plain")
    out = {}
    for name, cfg in settings.items():
        run_dir = root / name
        if name != "plain":
            run_dir.mkdir()
            shutil.copy(root / "plain" / "nominal.h5", run_dir / "nominal.h5")
        run_identify(cfg, run_dir)
        run_design(cfg, run_dir)
        out[name] = (cfg, run_dir)
    return out


def _read(runs, name, kind):
    return load_artifact(runs[name][1] / f"{kind}.h5")


# --- the default path: nothing new in rom.h5, the same bits as the code path it always took ---


def test_without_performance_outputs_rom_h5_is_the_plain_tvera_of_the_experiments(runs):
    cfg, run_dir = runs["plain"]
    rom, nominal = _read(runs, "plain", "rom"), load_artifact(run_dir / "nominal.h5")
    assert not {"C_z", "pod_basis", "pod_singular_values"} & set(rom.keys())
    assert "performance_outputs" not in rom.attrs
    model = CheckedModel(Heat1D(n=N_X), "heat1d")
    p, q = cfg.identify.p, cfg.identify.q
    exp = impulse_experiments(model, model.initial_state(), np.asarray(nominal["u"]), 0.01, N + p - 1)
    floor = roundoff_floor(np.abs(exp.y_nominal).max(), 0.01, p, q, model.n_y, model.n_u)
    rz = tvera(exp.markov, N, p, q, rank_tol=cfg.identify.rank_tol, floor=floor)
    for name, arr in (("A", rz.A), ("B", rz.B), ("C", rz.C), ("order", rz.order),
                      ("singular_values", rz.singular_values), ("markov", exp.markov[: N + 1])):
        np.testing.assert_array_equal(rom[name], arr, err_msg=name)
    assert rom.attrs["markov_rel_error"] == markov_rel_error(rom_markov(rz.A, rz.B, rz.C), exp.markov, N)


def test_without_performance_outputs_the_gains_are_the_sensor_weighted_lqg(runs):
    """No design weights in the config: the task's. heat1d's cost weighs mean_i dx_i^2 by w_k and
    ||u||^2 by 0.01, so Q_y = Q_f = I / n_y = 0.2 I on the schedule w_k / max w, R = 0.01 I."""
    rom, gains = _read(runs, "plain", "rom"), _read(runs, "plain", "gains")
    A, B, C = (np.asarray(rom[k]) for k in ("A", "B", "C"))
    s = _w() / 1.0                                           # w_k / max w; max w = hold_weight = 1
    Q_all = 0.2 * s[:, None, None] * (np.swapaxes(C, 1, 2) @ C)
    Q, Q_N = Q_all[:-1], Q_all[-1]
    np.testing.assert_allclose(gains["Q"][:-1], Q, rtol=1e-13, atol=1e-16 * np.abs(Q).max())
    np.testing.assert_allclose(gains["Q"][-1], Q_N, rtol=1e-13, atol=1e-16 * np.abs(Q_N).max())
    assert gains.attrs["weight_schedule"] == "task"
    L, S = lqr_gains(A, B, Q, 0.01 * np.eye(5), Q_N)
    np.testing.assert_allclose(gains["L"], L, rtol=1e-10, atol=1e-12 * np.abs(L).max())
    np.testing.assert_allclose(gains["S"], S, rtol=1e-10, atol=1e-12 * np.abs(S).max())
    K, P = kalman_gains(A, B, C, np.eye(5), np.eye(5), 0.0 * np.eye(A.shape[1]))
    np.testing.assert_array_equal(gains["K"], K)
    np.testing.assert_array_equal(gains["P"], P)


# --- performance outputs -------------------------------------------------------------------


def test_rom_h5_holds_the_field_outputs(runs):
    rom, plain = _read(runs, "pod", "rom"), _read(runs, "plain", "rom")
    r = np.shape(rom["A"])[1]
    assert np.shape(rom["C"]) == (N + 1, 5, r)
    assert np.shape(rom["C_z"]) == (N + 1, MODES, r)
    U = np.asarray(rom["pod_basis"])
    assert U.shape == (N_X, MODES)
    np.testing.assert_allclose(U.T @ U, np.eye(MODES), atol=1e-13)
    assert rom.attrs["performance_outputs"] == "pod" and rom.attrs["pod_modes"] == MODES
    assert rom.attrs["pod_energy_outside_sketch"] < 1e-12     # l = min(4 + 20, n_x): the whole space
    # the basis is numpy's SVD of the stacked snapshots (x^{(j,i)}_k - xbar_k) / eps
    model = CheckedModel(Heat1D(n=N_X), "heat1d")
    nominal = load_artifact(runs["pod"][1] / "nominal.h5")
    snaps = []
    impulse_experiments(model, model.initial_state(), np.asarray(nominal["u"]), 0.01, N + 2,
                        on_states=lambda k, j, i, D: snaps.append(D.copy()))
    _, s, Vt = np.linalg.svd(np.concatenate(snaps), full_matrices=False)
    np.testing.assert_allclose(rom["pod_singular_values"], s[:MODES], rtol=1e-10)
    np.testing.assert_allclose(np.abs(np.sum(Vt[:MODES].T * U, axis=0)), 1.0, atol=1e-10)
    assert rom.attrs["pod_energy_captured"] == pytest.approx(np.sum(s[:MODES] ** 2) / np.sum(s**2), rel=1e-10)
    # markov is y's, the same experiments as without z; C reproduces it, C_z reproduces z's
    np.testing.assert_array_equal(rom["markov"], plain["markov"])
    err = markov_rel_error(rom_markov(rom["A"], rom["B"], rom["C"]), rom["markov"], N)
    assert err == pytest.approx(rom.attrs["markov_rel_error"]) and err < 1e-3
    assert rom.attrs["markov_z_rel_error"] < 1e-3
    assert rom.attrs["model_steps"] == 2 * plain.attrs["model_steps"]


def test_c_z_reproduces_the_pod_coefficients_of_the_experiments(runs):
    """Independent truth: the black box's own state response U' dx_k/du_j by finite differences,
    projected on the stored basis, against the ROM's C_z A ... B."""
    cfg, run_dir = runs["pod"]
    rom, nominal = _read(runs, "pod", "rom"), load_artifact(run_dir / "nominal.h5")
    U = np.asarray(rom["pod_basis"])
    h_rom = rom_markov(rom["A"], rom["B"], rom["C_z"])
    for j in (2, 9):
        truth = _field_response(np.asarray(nominal["u"]), j, 1) @ U      # U' dx_k / du_j[1], k = j+1 .. N
        np.testing.assert_allclose(h_rom[j + 1:, j, :, 1], truth, rtol=0, atol=1e-3 * np.abs(truth).max())


def _field_response(u: np.ndarray, j: int, channel: int, eps: float = 0.01) -> np.ndarray:
    """The black box's own ``dx_k / du_j[channel]``, k = j+1 .. N, by a one-sided difference of
    two rollouts of the built-in heat1d: (N - j, n_x)."""
    model = Heat1D(n=N_X)
    xs = [model.initial_state()[None]]
    for k in range(N):
        xs.append(model.step(xs[-1], u[k][None], k))
    kick = u[j].copy()
    kick[channel] += eps
    xk = model.step(xs[j], kick[None], j)
    out = []
    for k in range(j + 1, N + 1):
        out.append((xk - xs[k])[0] / eps)
        if k < N:
            xk = model.step(xk, u[k][None], k)
    return np.array(out)


def test_design_with_c_z_weighs_the_field_by_the_task(runs):
    rom, gains = _read(runs, "pod", "rom"), _read(runs, "pod", "gains")
    A, B, C, C_z = (np.asarray(rom[k]) for k in ("A", "B", "C", "C_z"))
    w = _w()
    Ct, Czt = np.swapaxes(C, 1, 2), np.swapaxes(C_z, 1, 2)
    # no design weights: the task's; with performance outputs the sensors get none (Q_y = Q_f = 0)
    # and R = heat1d's control weight 0.01 I
    Q = 0.0 * (Ct @ C) + (w / N_X)[:, None, None] * (Czt @ C_z)
    np.testing.assert_allclose(gains["Q"], Q, rtol=1e-12, atol=1e-14 * np.abs(Q).max())
    L, _ = lqr_gains(A, B, Q[:-1], 0.01 * np.eye(5), Q[-1])
    np.testing.assert_allclose(gains["L"], L, rtol=1e-10, atol=1e-12 * np.abs(L).max())
    # the filter reads the sensors only
    K, _ = kalman_gains(A, B, C, np.eye(5), np.eye(5), np.zeros((A.shape[1],) * 2))
    np.testing.assert_allclose(gains["K"], K, rtol=1e-10, atol=1e-12)
    assert np.shape(gains["K"]) == (N + 1, A.shape[1], 5)
    assert gains.attrs["performance_weight"]


def test_the_field_weight_approximates_the_task_state_term(runs):
    """(1 / n_x) ||C_z A .. B||^2, the design's weight on the ROM's response, against the task's
    mean_i dx_i^2 on the black box's own response dx_k / du_j (finite differences): never above
    it, and close to it where the modes capture the field's energy."""
    rom, nominal = _read(runs, "pod", "rom"), load_artifact(runs["pod"][1] / "nominal.h5")
    z = rom_markov(rom["A"], rom["B"], rom["C_z"])                      # (N+1, N, r_z, n_u)
    for j in (2, 9):
        dx = _field_response(np.asarray(nominal["u"]), j, 0)            # (N - j, n_x)
        weight = np.sum(z[j + 1:, j, :, 0] ** 2, axis=1) / N_X
        true = np.mean(dx**2, axis=1)
        # orthonormal modes never add energy (the ROM's error is below 1 %), and 4 modes of the
        # 10-point field keep over 90 % of this response's
        assert np.all(weight <= 1.01 * true)
        assert weight.sum() >= 0.9 * true.sum()


# --- the task weight schedule --------------------------------------------------------------


def test_task_schedule_scales_the_sensor_weights_by_w_over_its_max(runs):
    rom, gains = _read(runs, "task", "rom"), _read(runs, "task", "gains")
    C = np.asarray(rom["C"])
    s = _w() / _w().max()
    Q = s[:, None, None] * (np.swapaxes(C, 1, 2) @ C)
    np.testing.assert_allclose(gains["Q"], Q, rtol=1e-12, atol=1e-16 * np.abs(Q).max())
    assert gains.attrs["weight_schedule"] == "task"
    plain = _read(runs, "plain", "gains")
    np.testing.assert_array_equal(gains["K"], plain["K"])            # the filter does not change
    assert not np.allclose(gains["L"], plain["L"])


def test_task_schedule_with_performance_outputs(runs):
    rom, gains = _read(runs, "pod_task", "rom"), _read(runs, "pod_task", "gains")
    C, C_z = np.asarray(rom["C"]), np.asarray(rom["C_z"])
    w = _w()
    Q = (w / w.max())[:, None, None] * (np.swapaxes(C, 1, 2) @ C) + (w / N_X)[:, None, None] * (
        np.swapaxes(C_z, 1, 2) @ C_z)
    np.testing.assert_allclose(gains["Q"], Q, rtol=1e-12, atol=1e-14 * np.abs(Q).max())


# --- bad settings, named before anything runs -----------------------------------------------


def test_more_modes_than_states_is_refused(tmp_path):
    cfg = _cfg(identify={"performance_outputs": {"kind": "pod", "modes": N_X + 1}})
    with pytest.raises(ConfigError, match=r"identify\.performance_outputs\.modes"):
        run_identify(cfg, tmp_path)


def test_the_order_cap_counts_the_performance_outputs(tmp_path):
    # p (n_y + r_z) = 3 (5 + 4) = 27 > q n_u = 15: the cap's limit is q n_u either way
    cfg = _cfg(identify={"order": 16, "performance_outputs": {"kind": "pod", "modes": MODES}})
    with pytest.raises(ConfigError, match=r"min\(p \(n_y \+ modes\), q n_u\)"):
        run_identify(cfg, tmp_path)


def test_a_task_schedule_without_a_task_state_weight_is_refused(tmp_path):
    data = tiny_config(design={**UNIT, "weight_schedule": "task"}, cost={"transient_weight": 0.0, "hold_weight": 0.0})
    with pytest.raises(ConfigError, match=r"design\.weight_schedule"):
        run_design(config_from_dict(data), tmp_path)
