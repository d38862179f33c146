"""controlgym's environments as black boxes (``model: {name: controlgym, params: {env: ...}}``).

Truth: the environment's own ``step`` with its noise off (row by row, as controlgym runs it),
and for a linear system the exact Markov parameters ``C A^(k-j-1) B`` of its matrices, which
the identify stage must recover from the black box. Skipped where controlgym is not installed,
except the message that says how to install it.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from soc_cli import build_model, load_artifact, load_config, run_identify, run_optimize
from soc_cli.config import config_from_dict
from soc_cli.errors import ModelError
from soc_cli.models import controlgym as adapter

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
HAVE_CONTROLGYM = importlib.util.find_spec("controlgym") is not None
needs_controlgym = pytest.mark.skipif(not HAVE_CONTROLGYM, reason="controlgym is not installed (pip install 'soc_cli[controlgym]')")


def gym(env: str, **params):
    return build_model({"name": "controlgym", "params": {"env": env, **params}})


def test_without_controlgym_the_error_says_how_to_install_it(monkeypatch):
    for name in [m for m in sys.modules if m == "controlgym" or m.startswith("controlgym.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None)
    with pytest.raises(ModelError, match=r"controlgym is not installed; pip install 'soc_cli\[controlgym\]'"):
        gym("burgers")


# The nonlinear PDEs on small grids (the environment's step recomputes its ETDRK4 coefficients
# at every call), the linear PDEs and two of the .mat systems at their defaults.
ENVS = [
    ("burgers", {"n_state": 32, "n_action": 4, "n_observation": 4}),
    ("allen_cahn", {"n_state": 32, "n_action": 4, "n_observation": 4}),
    ("cahn_hilliard", {"n_state": 32, "n_action": 4, "n_observation": 4}),
    ("fisher", {"n_state": 32, "n_action": 4, "n_observation": 4}),
    ("ginzburg_landau", {"n_state": 32, "n_action": 4, "n_observation": 4}),
    ("kuramoto_sivashinsky", {"n_state": 32, "n_action": 4, "n_observation": 4}),
    ("korteweg_de_vries", {"n_state": 32, "n_action": 4, "n_observation": 4, "integration_time": 1e-4}),
    ("convection_diffusion_reaction", {}),
    ("wave", {"n_state": 64}),
    ("schrodinger", {"n_state": 64}),
    ("ac1", {}),
    ("he1", {}),
]


@needs_controlgym
@pytest.mark.parametrize("env, params", ENVS, ids=[e for e, _ in ENVS])
def test_batched_step_and_observe_are_the_environments_own_without_noise(env, params):
    model = gym(env, **params)
    inner = model.inner
    assert inner.batched, "the batched nonlinear term should match the environment's own"
    rng = np.random.default_rng(0)
    B = 3
    x = model.initial_state()[None] + 0.05 * rng.standard_normal((B, model.n_x))
    u = 0.2 * rng.standard_normal((B, model.n_u))
    stepped = model.step(x, u, 0)
    observed = model.observe(x)
    for i in range(B):
        inner.env.reset(state=x[i].copy())
        observation, *_, info = inner.env.step(u[i])
        reference = info["state"]
        assert np.abs(stepped[i] - reference).max() <= 1e-12 * np.abs(reference).max()
        assert np.allclose(observed[i], observation, rtol=1e-14, atol=1e-14)  # its sensor noise is off
    assert model.dt == inner.env.sample_time
    assert "torch" not in sys.modules or importlib.util.find_spec("torch") is not None


@needs_controlgym
def test_pde_metadata_and_the_environments_task():
    model = gym("convection_diffusion_reaction", action_limit=2.0)
    env = model.inner.env
    assert (model.n_x, model.n_u, model.n_y) == (200, 8, 10)
    assert np.array_equal(model.coords, env.domain_coordinates)
    assert np.array_equal(model.u_lower, np.full(8, -2.0)) and np.array_equal(model.u_upper, np.full(8, 2.0))
    assert len(model.input_names) == 8 and model.output_names[0] == "sensor@0.000"
    # the environment's stage cost (x - target)' Q (x - target) + u' R u, Q = R = I: the state term is a
    # mean over the 200 states, so state_weight = Q n_x
    assert model.default_cost() == {"target": 0.0, "hold_start": 0.0, "transient_weight": 1.0, "hold_weight": 1.0,
                                    "covariance_weight": 0.0, "state_weight": 200.0, "control_weight": 1.0}
    # the initial pulse is the mean one: its random amplitude and spread have width 0
    assert np.allclose(model.initial_state(), 1.0 / np.cosh((env.domain_coordinates - 0.5) / 0.05))
    wave = gym("wave", n_state=64)
    assert wave.grid_shape == (2, 32) and wave.coords.shape == (64, 2)


@needs_controlgym
@pytest.mark.parametrize("params, fragments", [
    ({"env": "burger"}, ("model.params.env", "did you mean 'burgers'")),
    ({}, ("model.params.env", "required")),
    ({"env": "burgers", "sensor_noise_cov": 0.1}, ("model.params.sensor_noise_cov", "switched off", "noise.")),
    ({"env": "ac1", "noise_cov": 0.1}, ("model.params.noise_cov",)),
    ({"env": "burgers", "colour": "red"}, ("model.params", "colour", "n_state")),
    ({"env": "burgers", "n_state": 33}, ("model.params", "refused", "even")),
])
def test_bad_params_are_named(params, fragments):
    with pytest.raises(ModelError) as info:
        build_model({"name": "controlgym", "params": params})
    for fragment in fragments:
        assert fragment in str(info.value), str(info.value)


@needs_controlgym
def test_identified_markov_parameters_of_a_linear_environment_are_exact(tmp_path):
    """identify on ac1 (5 states, 3 inputs, 3 outputs) recovers C A^(k-j-1) B."""
    cfg = config_from_dict({
        "model": {"name": "controlgym", "params": {"env": "ac1"}},
        "horizon": {"steps": 12},
        "noise": {"process_cov": 0.01, "measurement_cov": 0.01},
        "optimize": {"method": "lbfgsb", "max_iter": 2, "ensemble_size": 6},
        "identify": {"p": 3, "q": 3, "max_lag": None},
    })
    run_optimize(cfg, tmp_path)
    run_identify(cfg, tmp_path)
    markov = np.asarray(load_artifact(tmp_path / "rom.h5")["markov"])
    env = build_model(cfg.model).inner.env
    A, B, C = env.A, env.B2, env.C
    exact = np.zeros_like(markov)
    for k in range(markov.shape[0]):
        for j in range(k):
            exact[k, j] = C @ np.linalg.matrix_power(A, k - j - 1) @ B
    assert np.linalg.norm(markov - exact) <= 1e-8 * np.linalg.norm(exact)


@needs_controlgym
@pytest.mark.parametrize("name", ["controlgym_cdr.yaml", "controlgym_burgers.yaml", "controlgym_he1.yaml"])
def test_shipped_configs_load_and_build(name):
    cfg = load_config(CONFIGS / name)
    model = build_model(cfg.model, base_dir=cfg.base_dir)
    assert model.inner.env_id in name.replace("cdr", "convection_diffusion_reaction")
    if name == "controlgym_he1.yaml":   # the benchmark as the environment states it
        assert cfg.horizon.steps == model.inner.n_steps and cfg.design.measure_initial
        assert not cfg.cost.model_fields_set and not cfg.noise.model_fields_set


@needs_controlgym
def test_controllers_stay_importable_on_demand():
    """The stand-in for controlgym.controllers imports the real subpackage at its first use
    (here torch is missing, so that first use is the ImportError torch's absence gives)."""
    adapter.import_envs()
    import controlgym

    assert controlgym.make is not None
    if importlib.util.find_spec("torch") is None:
        with pytest.raises(ImportError, match="torch"):
            controlgym.controllers.LQR


# --- the benchmark's own problem: performance outputs, disturbance channels, noise statistics ---

BENCH_ENVS = ["he1", "he2", "he4", "ac4", "ac6", "dis1", "toy", "umv", "cm1"]


def noisy_env(env_id: str):
    """The environment as controlgym builds it, with its own noise on (the truth for the statistics)."""
    import warnings

    envs = adapter.import_envs()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        return envs.LinearControlEnv(id=env_id, seed=0)


@needs_controlgym
@pytest.mark.parametrize("env_id", BENCH_ENVS)
def test_performance_outputs_are_the_environments_and_weigh_its_reward(env_id):
    model = gym(env_id).inner
    env = noisy_env(env_id)
    assert (model.n_w, model.n_z, model.n_steps) == (env.n_disturbance, env.C1.shape[0], env.n_steps)
    for name in ("Q", "R", "S", "B1", "C1", "D12", "D21"):
        assert np.array_equal(getattr(model, name), getattr(env, name)), name
    rng = np.random.default_rng(1)
    B = 4
    x = rng.standard_normal((B, model.n_x))
    u = rng.standard_normal((B, model.n_u))
    z = model.performance(x, u)
    assert z.shape == (B, model.n_z)
    weight = model.default_cost()["control_weight"]
    extra = np.zeros((model.n_u, model.n_u)) if weight == 0.0 else np.asarray(weight, dtype=float)
    zero_w = np.zeros(model.n_w)
    for i in range(B):
        env.state = x[i].copy()
        assert np.allclose(z[i], env._get_output(u[i], zero_w), rtol=1e-13, atol=1e-13)
        # the benchmark cost (||z||^2 plus the part of R that D12'D12 lacks) is minus the env's reward
        reward = env.get_reward(u[i], None, zero_w, None)
        mine = z[i] @ z[i] + u[i] @ extra @ u[i]
        assert abs(mine + reward) <= 1e-12 * max(1.0, abs(reward))
    assert (extra != 0).any() == (env_id == "ac6")  # R = lambda_max(D12'D12) I on ac1, ac6, ac8


@needs_controlgym
@pytest.mark.parametrize("env_id", BENCH_ENVS)
def test_a_trajectory_stepped_with_w_is_the_environments_noisy_trajectory(env_id):
    model = gym(env_id)  # through the framework's wrapper: step(x, u, k) stays the noise-free one
    inner = model.inner
    env = noisy_env(env_id)
    rng = np.random.default_rng(2)
    x = inner.initial_state() + 0.3 * rng.standard_normal(inner.n_x)
    env.reset(state=x.copy())
    env.state = x.copy()
    mine = x[None].copy()
    for k in range(25):
        u = 0.1 * rng.standard_normal(inner.n_u)
        w = rng.standard_normal(inner.n_w)
        *_, info = env.step(u, w)
        mine = inner.step(mine, u[None], k, w[None])
        assert np.allclose(mine[0], info["state"], rtol=1e-12, atol=1e-12 * np.abs(info["state"]).max())
    x2 = rng.standard_normal((3, inner.n_x))
    u2 = rng.standard_normal((3, inner.n_u))
    assert np.array_equal(inner.step(x2, u2, 0, None), model.step(x2, u2, 0))
    assert np.allclose(inner.step(x2, u2, 0, np.zeros((3, inner.n_w))), model.step(x2, u2, 0), rtol=0, atol=0)


@needs_controlgym
@pytest.mark.parametrize("env_id", BENCH_ENVS)
def test_default_noise_and_initial_spread_are_the_environments_statistics(env_id):
    inner = gym(env_id).inner
    env = noisy_env(env_id)
    noise = inner.default_noise()
    assert set(noise) == {"process_cov", "measurement_cov", "initial_cov"} and noise["initial_cov"] == "model"
    assert noise["process_cov"] == env.noise_cov  # w ~ N(0, noise_cov I) on the n_w channels
    V = np.asarray(noise["measurement_cov"])
    DD = env.noise_cov * env.D21 @ env.D21.T
    singular = np.linalg.eigvalsh(DD)[0] <= 1e-12 * max(np.linalg.eigvalsh(DD)[-1], 0)
    assert (inner.measurement_floor > 0) == singular
    assert np.allclose(V, DD + inner.measurement_floor * np.eye(inner.n_y), rtol=1e-15, atol=0)
    lam = np.linalg.eigvalsh(V)
    assert lam[0] > 0 and lam[-1] / lam[0] <= 1.1e10 * max(1.0, np.linalg.eigvalsh(env.C @ env.C.T)[-1] / 0.1 + 1)
    assert np.allclose(inner.noise_cross_cov, env.noise_cov * env.D21.T, rtol=0, atol=0)
    F = inner.initial_spread()
    assert F.shape[0] == inner.n_x
    assert np.allclose(F @ F.T, env.random_init_state_cov * np.eye(inner.n_x), rtol=1e-15, atol=0)
    assert np.array_equal(inner.initial_state(), env.init_state)
    if env_id in ("he1", "toy", "umv", "dis1"):  # noise-free sensors
        assert singular


@needs_controlgym
def test_the_noise_statistics_match_the_environments_own_draws():
    """he4: D21 and B1 share w, so the sensor noise is correlated with the disturbance; the
    environment's own sampler (4000 steps from one state) agrees with the offered covariances."""
    inner = gym("he4").inner
    env = noisy_env("he4")
    x = np.ones(inner.n_x)
    u = np.zeros(inner.n_u)
    n = 4000
    v = np.empty((n, inner.n_y))
    d = np.empty((n, inner.n_x))
    for i in range(n):
        env.state = x.copy()
        y, *_, info = env.step(u)
        v[i] = y - env.C @ x
        d[i] = info["state"] - inner.step(x[None], u[None], 0)[0]
    V = np.asarray(inner.default_noise()["measurement_cov"]) - inner.measurement_floor * np.eye(inner.n_y)
    W = inner.default_noise()["process_cov"] * inner.B1 @ inner.B1.T
    M = inner.B1 @ inner.noise_cross_cov  # E[B1 w v']
    tol = 4 * np.sqrt(2 / n)
    assert np.abs(v.T @ v / n - V).max() <= tol * np.abs(V).max()
    assert np.abs(d.T @ d / n - W).max() <= tol * np.abs(W).max()
    assert np.abs(d.T @ v / n - M).max() <= tol * np.sqrt(np.abs(W).max() * np.abs(V).max())
    assert np.abs(M).max() > 5 * tol * np.sqrt(np.abs(W).max() * np.abs(V).max())  # the correlation is real


@needs_controlgym
def test_pdes_offer_their_weights_and_target_and_refuse_w():
    inner = gym("convection_diffusion_reaction").inner
    env = inner.env
    assert np.array_equal(inner.Q, env.Q) and np.array_equal(inner.R, env.R) and not inner.S.any()
    assert np.array_equal(inner.target, env.target_state) and inner.n_steps == env.n_steps
    cost = inner.benchmark_cost()
    assert cost["state_weight"] == env.Q[0, 0] * inner.n_x and cost["control_weight"] == env.R[0, 0]
    assert cost["target"] == 0.0 and cost == inner.default_cost()
    assert inner.default_noise() == {}
    x = inner.initial_state()[None]
    with pytest.raises(ModelError, match="only on the linear systems"):
        inner.step(x, np.zeros((1, inner.n_u)), 0, np.zeros((1, 3)))
    with pytest.raises(ModelError, match="linear systems only"):
        inner.performance(x, np.zeros((1, inner.n_u)))


# --- degenerate tasks (Q - S R^-1 S' = 0 on unstable modes) and the exact LQG yardstick -------


def exact_problem(inner):
    """The environment's problem as the exact LQG's arguments (its own noise statistics)."""
    from soc_cli.numerics.control.exact_lqg import measurement_floor

    Sigma_w = inner.noise_cov * np.eye(inner.n_w)
    Sigma0 = inner.random_init_state_cov * np.eye(inner.n_x)
    delta = measurement_floor(inner.C, inner.B1, inner.D21, Sigma_w, Sigma0)
    return dict(A=inner._A, B=inner._B, C=inner.C, Q=inner.Q, R=inner.R, S=inner.S, G=inner.B1, H=inner.D21,
                Sigma_w=Sigma_w, Sigma_v=delta * np.eye(inner.n_y), m0=inner.initial_state(), Sigma0=Sigma0)


@needs_controlgym
@pytest.mark.parametrize("env_id", ["he1", "he4", "ac4"])
def test_degenerate_tasks_are_detected_and_their_loop_stays_bounded(env_id):
    """D12 square and invertible: the finite-horizon optimum with terminal weight 0 lets the
    uncosted unstable modes grow over the environment's 1000 steps (he1 overflows to NaN); the
    stabilizing terminal weight keeps the state bounded."""
    from soc_cli.numerics.control.exact_lqg import LQGSystem, exact_lqg, simulate_exact_lqg, stabilizing_terminal_weight

    inner = gym(env_id).inner
    p = exact_problem(inner)
    N = inner.n_steps
    tw = stabilizing_terminal_weight(p["A"], p["B"], p["Q"], p["R"], p["S"])
    assert tw.degenerate and tw.reason.startswith("degenerate task") and "\n" not in tw.reason
    assert np.all(np.abs(tw.modes) > 1)
    with np.errstate(all="ignore"):
        bare = exact_lqg(LQGSystem(**p), N=N)
        _, _, x_bare = simulate_exact_lqg(bare, LQGSystem(**p), runs=20, rng=np.random.default_rng(0))
    assert not np.all(np.isfinite(x_bare)) or np.abs(x_bare).max() > 1e5
    sol = exact_lqg(LQGSystem(**{**p, "R": tw.R}), N=N, Q_N=tw.Q_N)
    cost, _, x_N = simulate_exact_lqg(sol, LQGSystem(**p), runs=20, rng=np.random.default_rng(0), Q_N=tw.Q_N)
    assert np.all(np.isfinite(cost)) and np.abs(x_N).max() < 100


@needs_controlgym
@pytest.mark.parametrize("env_id", ["he2", "toy", "dis1"])
def test_detectable_tasks_keep_terminal_weight_zero(env_id):
    from soc_cli.numerics.control.exact_lqg import stabilizing_terminal_weight

    p = exact_problem(gym(env_id).inner)
    tw = stabilizing_terminal_weight(p["A"], p["B"], p["Q"], p["R"], p["S"])
    assert not tw.degenerate and not tw.Q_N.any() and np.array_equal(tw.R, p["R"])


@needs_controlgym
@pytest.mark.parametrize("env_id", ["toy", "he2"])
def test_the_benchmark_table_on_a_short_horizon(env_id):
    """bench/controlgym_table.py, CI-sized: its harness of controlgym's LQG is controlgym's own
    ``run`` (the same seeds give the same costs), the exact TV-LQG's Monte Carlo mean is its
    analytic expected cost, and no controller with the same information (controlgym's LQG from
    the mean) beats it."""
    import importlib.util as iu

    spec = iu.spec_from_file_location("controlgym_table", Path(__file__).resolve().parents[1] / "bench" / "controlgym_table.py")
    table = iu.module_from_spec(spec)
    spec.loader.exec_module(table)
    N, seeds = 150, 6
    true_x0 = table.controlgym_lqg(env_id, seeds, N)
    controller = adapter.import_controller_module("lqg").LQG(table._env(env_id, N))
    theirs = [-controller.run(seed=s) for s in range(seeds)]
    assert np.allclose(true_x0["costs_run"], theirs, rtol=1e-12, atol=0)
    exact = table.exact_tvlqg(env_id, runs=400, N=N)
    assert abs(exact["mean"] - exact["analytic"]) <= 4 * exact["se"]
    mean = table.controlgym_lqg(env_id, seeds, N, from_mean=True)
    assert exact["analytic"] <= mean["mean"] + 3 * mean["se"]


@needs_controlgym
@pytest.mark.parametrize("env_id", ["he1", "ac6"])
def test_empty_cost_and_noise_sections_state_the_benchmark(env_id):
    """``cost: {}`` and ``noise: {}``: the task is the environment's H2 cost (a run's realized
    cost is minus the environment's total reward on the same trajectory) and the noise its own
    statistics."""
    from soc_cli.stages.problem import build_problem

    cfg = config_from_dict({"model": {"name": "controlgym", "params": {"env": env_id}}, "horizon": {"steps": 30},
                            "cost": {}, "noise": {}})
    model = build_model(cfg.model)
    problem = build_problem(cfg, model)
    inner = model.inner
    env = noisy_env(env_id)
    cost = problem.cost
    assert cost.performance is not None and cost.on_performance and not np.any(cost.weights)
    rng = np.random.default_rng(3)
    x = rng.standard_normal((5, inner.n_x))
    u = rng.standard_normal((5, inner.n_u))
    mine = np.zeros(5)
    for k in range(3):
        mine += cost.performance_term(k, model.performance(x, u)) + cost.control_term(u)
    zero_w = np.zeros(inner.n_w)
    for i in range(5):
        env.state = x[i].copy()
        reward = env.get_reward(u[i], None, zero_w, None)
        assert abs(mine[i] + 3 * reward) <= 1e-12 * max(1.0, abs(reward))
    noise = inner.default_noise()
    assert np.allclose(problem.W, noise["process_cov"] * np.eye(inner.n_w), rtol=0, atol=0)
    assert np.array_equal(problem.V, np.asarray(noise["measurement_cov"]))
    F = inner.initial_spread()
    assert np.array_equal(problem.initial_factor, F) and problem.n_w == inner.n_w
