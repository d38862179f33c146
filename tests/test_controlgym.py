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
    assert model.default_cost() == {"target": 0.0, "hold_start": 0.0, "transient_weight": 1.0, "hold_weight": 1.0,
                                    "covariance_weight": 0.0, "control_weight": 1.0 / 200}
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
@pytest.mark.parametrize("name", ["controlgym_cdr.yaml", "controlgym_burgers.yaml"])
def test_shipped_configs_load_and_build(name):
    cfg = load_config(CONFIGS / name)
    model = build_model(cfg.model, base_dir=cfg.base_dir)
    assert model.inner.env_id in name.replace("cdr", "convection_diffusion_reaction")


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
