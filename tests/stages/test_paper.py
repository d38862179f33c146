"""The paper's experiment end to end, with the acceptance criteria of the issues (slow: ~2 min).

Run with ``make test-paper`` (``pytest -m slow``); ``make test`` leaves it out.
"""

import json

import numpy as np
import pytest

from soc_cli import load_config
from soc_cli.artifacts import read_artifact
from soc_cli.stages import run_pipeline

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory):
    """The paper's setting: heaters that may cool (no saturation), as in its Sec. IV."""
    run_dir = tmp_path_factory.mktemp("paper")
    cfg = load_config("configs/heat1d_paper.yaml").with_overrides({"evaluate.saturate": False})
    run_pipeline(cfg, run_dir)
    return cfg, run_dir, json.loads((run_dir / "summary.json").read_text())


def test_nominal_holds_the_band(paper_run):
    """The nominal belief mean is at 150 +/- 3 F over the whole slab from 37.5 s to 62.5 s."""
    _, run_dir, _ = paper_run
    nominal = read_artifact(run_dir / "nominal.h5", "nominal")
    hold = np.arange(251) * 0.25 >= 37.5
    assert np.abs(nominal["belief_mean"][hold] - 150.0).max() < 3.0


def test_closed_loop_meets_the_task(paper_run):
    _, _, summary = paper_run
    c = summary["controllers"]
    assert summary["runs"] == 1000
    assert c["closed_loop"]["in_band_fraction"] >= 0.95
    assert c["open_loop"]["in_band_fraction"] < 0.5 * c["closed_loop"]["in_band_fraction"]
    assert c["open_loop"]["expected_cost"] > 1.5 * c["closed_loop"]["expected_cost"]
    # ROM-LQG within 10 % of the full-order LQG on the exact linearization.
    assert c["closed_loop"]["expected_cost"] <= 1.10 * c["oracle"]["expected_cost"]
    assert summary["saturate"] is False
    assert all(m["saturated_fraction"] == 0.0 for m in c.values())


def test_rom_order_and_error(paper_run):
    _, _, summary = paper_run
    assert 15 <= summary["rom"]["order"] <= 30
    assert summary["rom"]["markov_rel_error"] < 1e-4
