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
    # ROM-LQG, its field weighed through the performance outputs, as good as the full-order LQG
    # on the exact linearization (issue 10: ratio <= 1.005).
    assert c["closed_loop"]["expected_cost"] <= 1.005 * c["oracle"]["expected_cost"]
    assert summary["saturate"] is False
    assert all(m["saturated_fraction"] == 0.0 for m in c.values())


@pytest.fixture(scope="module")
def saturated_run(paper_run, tmp_path_factory):
    """The same artifacts evaluated with the heaters clipped to [0, 20] (the config's default)."""
    cfg, paper_dir, _ = paper_run
    run_dir = tmp_path_factory.mktemp("saturated")
    for name in ("nominal.h5", "rom.h5", "gains.h5"):
        (run_dir / name).write_bytes((paper_dir / name).read_bytes())
    from soc_cli.stages import evaluate

    evaluate.run(load_config("configs/heat1d_paper.yaml").with_overrides({"evaluate.figures": False}), run_dir)
    return json.loads((run_dir / "summary.json").read_text()), read_artifact(run_dir / "evaluation.h5", "evaluation")


def test_mpc_beats_the_clipped_oracle_with_saturating_heaters(saturated_run):
    """Issue 10's required target: with the commands clipped, mpc above the full-order LQG oracle
    in both in-band share and expected cost (paired: the same noise for both)."""
    summary, ev = saturated_run
    c = summary["controllers"]
    assert summary["saturate"] is True
    assert c["closed_loop"]["saturated_fraction"] > 0.05          # the bounds bind
    assert c["mpc"]["in_band_fraction"] > c["oracle"]["in_band_fraction"]
    diff = np.asarray(ev["mpc"]["cost"]) - np.asarray(ev["oracle"]["cost"])
    assert diff.mean() < -5 * diff.std(ddof=1) / np.sqrt(diff.size)


def test_rom_order_and_error(paper_run):
    _, _, summary = paper_run
    assert 15 <= summary["rom"]["order"] <= 30
    assert summary["rom"]["markov_rel_error"] < 1e-4
