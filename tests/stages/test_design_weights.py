"""The design's weights follow the task unless the config sets them (docs: config reference, design)."""

import numpy as np
import pytest

from soc_cli.config import config_from_dict, section_hash
from soc_cli.errors import ConfigError
from soc_cli.models import build_model
from soc_cli.stages.problem import build_problem
from tests.tiny import tiny_config

POD = {"performance_outputs": {"kind": "pod", "modes": 4}}


def _problem(**sections):
    cfg = config_from_dict(tiny_config(**sections))
    return cfg, build_problem(cfg, build_model(cfg.model))


def test_no_design_weights_without_performance_outputs_are_the_tasks():
    """heat1d's task: w_k mean_i dx_i^2 + 0.01 ||u||^2, 5 sensors: Q_y = Q_f = I/5 on the task's
    schedule, R = 0.01 I."""
    cfg, p = _problem()
    np.testing.assert_array_equal(p.Q_y, np.eye(5) / 5)
    np.testing.assert_array_equal(p.Q_f, np.eye(5) / 5)
    np.testing.assert_array_equal(p.R, 0.01 * np.eye(5))
    assert cfg.design.weight_schedule == "task"


def test_no_design_weights_with_performance_outputs_leave_the_sensors_unweighted():
    cfg, p = _problem(identify=POD)
    np.testing.assert_array_equal(p.Q_y, np.zeros((5, 5)))
    np.testing.assert_array_equal(p.Q_f, np.zeros((5, 5)))
    np.testing.assert_array_equal(p.R, 0.01 * np.eye(5))
    assert cfg.design.weight_schedule == "constant"


def test_the_control_weight_follows_the_cost_section():
    cfg, p = _problem(cost={"hold_start": 2.0, "control_weight": 1e-7})
    np.testing.assert_array_equal(p.R, 1e-7 * np.eye(5))


def test_explicit_weights_win():
    cfg, p = _problem(identify=POD, design={"output_weight": [1.0, 2.0, 3.0, 4.0, 5.0], "control_weight": 0.5,
                                            "terminal_weight": 2.0})
    np.testing.assert_array_equal(p.Q_y, np.diag([1.0, 2.0, 3.0, 4.0, 5.0]))
    np.testing.assert_array_equal(p.R, 0.5 * np.eye(5))
    np.testing.assert_array_equal(p.Q_f, 2.0 * np.eye(5))
    assert cfg.design.weight_schedule == "constant"     # an explicit output weight keeps the paper's
    cfg, _ = _problem(design={"weight_schedule": "constant"})
    assert cfg.design.weight_schedule == "constant"     # and an explicit schedule wins too


def test_a_config_that_sets_every_weight_keeps_its_design_hash():
    """The resolved design section of a config that sets the weights is what it was before the
    weights could follow the task (hash of configs/heat1d_paper.yaml's design keys then)."""
    design = {"output_weight": 0.0, "control_weight": 0.01, "terminal_weight": 0.0}
    cfg = config_from_dict(tiny_config(design=design))
    assert cfg.resolved()["design"] == {**design, "initial_cov": 0.0, "weight_schedule": "constant"}
    again = cfg.with_overrides({"evaluate.runs": 60})
    assert section_hash(again, "design") == section_hash(cfg, "design")


def test_a_task_control_weight_of_zero_is_named_as_the_tasks():
    with pytest.raises(ConfigError, match=r"design\.control_weight \(null: the task cost\.control_weight\).*positive"):
        _problem(cost={"hold_start": 2.0, "control_weight": 0.0})
