"""soc's oracle on a controlgym-like linear system is the exact TV-LQG (issue 19, target 1).

A small plugin (tests/plugins/benchmark.py: n_w disturbance channels, sensors with their own
noise drawn apart from the disturbance, an initial spread, performance outputs z = C1 x + D12 u,
the benchmark's task and noise as its defaults) run through ``soc run`` with ``cost: {}`` and
``noise: {}``. Truth: :func:`~soc_cli.numerics.control.exact_lqg.exact_lqg` on the plugin's own
matrices (an independent recursion), for the same problem: the sensor noise independent of w,
and y_k seen before u_k from k = 1 on (soc's filter starts from the prior: y_0 is not used).
The expected costs are compared analytically (:func:`loop_cost`: the closed loop's second moments,
no sampling error) and against the Monte Carlo means. The degenerate variant (D12 = I, A unstable:
the inputs can cancel z while a mode grows) is detected by the design and the oracle alike.
"""

import json

import numpy as np
import pytest

from soc_cli import build_model, load_artifact, load_config
from soc_cli.numerics.control.controllers import CONTROLLERS, ControllerInputs
from soc_cli.numerics.control.exact_lqg import (LinearLoop, LQGSystem, exact_lqg, loop_cost,
                                                stabilizing_terminal_weight)
from soc_cli.stages.linear import gains_from, noise_of, nominal_from, rom_from
from soc_cli.stages.problem import build_problem
from tests.clirun import invoke, write_yaml

N = 120
RUNS = 400


def _run(tmp_path, degenerate: bool, measure_initial: bool = False):
    cfg_path = write_yaml(tmp_path / "bench.yaml", {
        "model": {"factory": "tests.plugins.benchmark:make", "params": {"degenerate": degenerate}},
        "horizon": {"steps": N}, "cost": {}, "noise": {},
        "optimize": {"max_iter": 0, "ensemble_size": 4}, "identify": {"p": 8, "q": 8},
        "design": {"measure_initial": measure_initial},
        "evaluate": {"runs": RUNS, "controllers": ["closed_loop", "oracle"]},
    })
    run = tmp_path / "run"
    result = invoke("run", "--config", cfg_path, "--run-dir", run, "--quiet")
    assert result.exit_code == 0, result.output
    cfg = load_config(cfg_path)
    model = build_model(cfg.model, base_dir=cfg.base_dir)
    problem = build_problem(cfg, model)
    rom = rom_from(load_artifact(run / "rom.h5"), problem)
    gains = gains_from(load_artifact(run / "gains.h5"), rom)
    inputs = ControllerInputs(model=model, nominal=nominal_from(load_artifact(run / "nominal.h5"), problem, states=True),
                              rom=rom, gains=gains, noise=noise_of(problem), cost=problem.cost, R=problem.R)
    oracle, _ = CONTROLLERS["oracle"].build(inputs)
    return run, result, model.inner, rom, gains, oracle


def _truth(m):
    """The plugin's problem as the exact LQG states it, the sensor noise drawn apart (H = 0)."""
    Q, R, S = m.C1.T @ m.C1, m.D12.T @ m.D12, m.C1.T @ m.D12
    return LQGSystem(A=m.A, B=m.B, C=m.C, Q=Q, R=R, S=S, G=m.B1, H=np.zeros((m.n_y, m.n_w)),
                     Sigma_w=m.noise_cov * np.eye(m.n_w), Sigma_v=m.sensor_cov * np.eye(m.n_y),
                     m0=np.zeros(m.n_x), Sigma0=m.spread ** 2 * np.eye(m.n_x))


@pytest.mark.parametrize("degenerate, measure_initial", [(False, False), (True, False), (False, True)],
                         ids=["regular", "degenerate", "measure_initial"])
def test_the_oracle_is_the_exact_tvlqg_and_the_rom_lqg_is_within_a_percent(tmp_path, degenerate, measure_initial):
    run, result, m, rom, gains, oracle = _run(tmp_path, degenerate, measure_initial)
    system = _truth(m)
    found = stabilizing_terminal_weight(system.A, system.B, system.Q, system.R, system.S)
    assert found.degenerate == degenerate
    exact = exact_lqg(LQGSystem(**{**system.__dict__, "R": found.R}), N, Q_N=found.Q_N,
                      observe_first=measure_initial)
    # the oracle's gains are the exact TV-LQG's (its Riccati recursion, its filter from the prior,
    # or from y_0 with design.measure_initial; a degenerate task's with the stabilizing terminal weight)
    assert np.abs(oracle.L - exact.L).max() <= 1e-8 * np.abs(exact.L).max()
    assert np.abs(oracle.K[:N] - exact.Kx).max() <= 1e-8 * np.abs(exact.Kx).max()
    assert oracle.K[0].any() == measure_initial == gains.K[0].any()
    # its loop's expected cost, by the closed loop's second moments, is the exact one (backward route)
    mine = loop_cost(system, LinearLoop(oracle.A, oracle.B, oracle.C, oracle.L, oracle.K))
    assert abs(mine.stage_cost - exact.stage_cost) <= 1e-9 * exact.stage_cost
    # seeing y_0 too is worth a little, never less than nothing
    other = exact_lqg(LQGSystem(**{**system.__dict__, "R": found.R}), N, Q_N=found.Q_N, observe_first=not measure_initial)
    assert (other.stage_cost <= exact.stage_cost) != measure_initial
    # the ROM-LQG from the black box alone: within 1 % of the exact cost, and bounded
    rom_loop = loop_cost(system, LinearLoop(rom.A, rom.B, rom.C, gains.L, gains.K))
    assert abs(rom_loop.stage_cost / exact.stage_cost - 1) <= 0.01
    assert np.trace(rom_loop.x_second_moment) <= 10 * np.trace(system.Sigma0 + system.G @ system.G.T)
    # the Monte Carlo means (the same noise for both) within 4 standard errors of the analytic costs
    summary = json.loads((run / "summary.json").read_text())["controllers"]
    for name, analytic in (("closed_loop", rom_loop.stage_cost), ("oracle", mine.stage_cost)):
        row = summary[name]
        assert abs(row["expected_cost"] - analytic) <= 4 * row["cost_std"] / np.sqrt(RUNS), (name, row, analytic)
    attrs = load_artifact(run / "gains.h5").attrs
    if degenerate:
        assert attrs["degenerate_task"].startswith("degenerate task: ")
        assert "terminal weight = the stabilizing Riccati solution" in result.output
    else:
        assert "degenerate_task" not in attrs and "degenerate" not in result.output


def test_without_the_stabilizing_terminal_weight_the_degenerate_loop_grows():
    """The truth behind the degenerate case: terminal weight 0 lets the unseen unstable modes
    grow over the horizon (the exact finite-horizon optimum), the stabilizing one does not."""
    from tests.plugins.benchmark import BenchmarkSystem

    m = BenchmarkSystem(degenerate=True, rho=1.3)
    system = _truth(m)
    T = 300
    bare = exact_lqg(system, T, observe_first=False)
    grows = loop_cost(system, LinearLoop(np.repeat(m.A[None], T, 0), np.repeat(m.B[None], T, 0),
                                         np.repeat(m.C[None], T + 1, 0), bare.L,
                                         np.concatenate([bare.Kx, np.zeros((1, m.n_x, m.n_y))])))
    found = stabilizing_terminal_weight(system.A, system.B, system.Q, system.R, system.S)
    held = exact_lqg(system, T, Q_N=found.Q_N, observe_first=False)
    kept = loop_cost(system, LinearLoop(np.repeat(m.A[None], T, 0), np.repeat(m.B[None], T, 0),
                                        np.repeat(m.C[None], T + 1, 0), held.L,
                                        np.concatenate([held.Kx, np.zeros((1, m.n_x, m.n_y))])))
    assert np.trace(grows.x_second_moment) > 1e6 * np.trace(kept.x_second_moment)
    assert np.trace(kept.x_second_moment) < 100
