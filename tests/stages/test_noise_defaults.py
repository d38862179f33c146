"""The model's default_noise() fills the noise keys a config leaves out (checked like the
config's); noise.initial_cov: model draws the initial states as x0 + F xi with the model's
initial_spread() F (Monte Carlo and the EnKF), Sigma_0 = F F' without an n_x x n_x matrix."""

import numpy as np
import pytest

from soc_cli.config import config_from_dict
from soc_cli.errors import ModelError
from soc_cli.models import CheckedModel
from soc_cli.numerics.planning import enkf
from soc_cli.numerics.simulation.montecarlo import RunNoise
from soc_cli.stages.linear import noise_of
from soc_cli.stages.problem import build_problem
from tests.plugins.disturbed import DisturbedChain

FACTORY = "tests.plugins.disturbed:make"


def _problem(noise_cfg: dict, **params):
    cfg = config_from_dict({"model": {"factory": FACTORY, "params": params}, "horizon": {"steps": 5},
                            "noise": noise_cfg})
    return cfg, build_problem(cfg, CheckedModel(DisturbedChain(**params), "chain"))


def test_default_noise_fills_only_the_keys_the_config_leaves_out():
    cfg, p = _problem({"measurement_cov": 2.0}, noise={"process_cov": [1.0, 2.0, 3.0], "measurement_cov": 9.0})
    np.testing.assert_array_equal(p.W, np.diag([1.0, 2.0, 3.0]))        # the model's (n_w = 3)
    np.testing.assert_array_equal(p.V, 2.0 * np.eye(2))                # the config's wins
    # an override keeps the keys left out left out
    again = build_problem(cfg.with_overrides({"noise.initial_cov": 0.5}), CheckedModel(
        DisturbedChain(noise={"process_cov": [1.0, 2.0, 3.0]}), "chain"))
    np.testing.assert_array_equal(again.W, np.diag([1.0, 2.0, 3.0]))
    np.testing.assert_array_equal(again.initial_var, np.full(8, 0.5))


@pytest.mark.parametrize("noise, message", [
    ({"process": 1.0}, r"default_noise\(\) has unknown keys \['process'\]"),
    ({"measurement_cov": "big"}, r"default_noise\(\)\['measurement_cov'\]"),
])
def test_default_noise_is_checked_like_the_config(noise, message):
    with pytest.raises(ModelError, match=message):
        _problem({}, noise=noise)


def test_a_default_noise_of_the_wrong_size_names_the_model():
    from soc_cli.errors import ConfigError

    with pytest.raises(ConfigError, match=r"noise.process_cov \(from the model's default_noise\(\)\)"):
        _problem({}, noise={"process_cov": [1.0, 2.0]})


def test_initial_cov_model_draws_f_xi_in_the_monte_carlo_and_the_enkf():
    cfg, p = _problem({"initial_cov": "model"}, r0=2)
    F = p.initial_factor
    assert F.shape == (8, 2)
    np.testing.assert_allclose(p.initial_var, np.diag(F @ F.T), rtol=1e-14)
    noise = noise_of(p)
    draws = RunNoise.draw(0, 0, 20000, 20000, 1, noise.initial_std, noise.W_sqrt, noise.V_sqrt, noise.initial_factor)
    # every draw lies in F's range, and their covariance is F F'
    coef, *_ = np.linalg.lstsq(F, draws.x0.T, rcond=None)
    np.testing.assert_allclose(F @ coef, draws.x0.T, atol=1e-12)
    np.testing.assert_allclose(np.cov(draws.x0.T), F @ F.T, atol=0.05 * np.abs(F @ F.T).max())
    ens = enkf.draw_noise(np.random.default_rng(0), 20000, 1, noise.initial_std, noise.W_sqrt, noise.V_sqrt,
                          initial_factor=F)
    np.testing.assert_allclose(np.cov(ens.x0.T), F @ F.T, atol=0.05 * np.abs(F @ F.T).max())


def test_initial_cov_model_without_initial_spread_is_a_clear_error():
    from tests.plugins.linear import LinearChain

    cfg = config_from_dict({"horizon": {"steps": 5}, "noise": {"initial_cov": "model"}})
    with pytest.raises(ModelError, match=r"initial_cov is 'model', but the model has no method initial_spread\(\)"):
        build_problem(cfg, CheckedModel(LinearChain(), "chain"))
