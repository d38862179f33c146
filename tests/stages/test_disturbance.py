"""Disturbances not at the actuators through the command line (issue 19, target 4, CI-sized):
heat1d with disturbance channels; rom.h5 carries B_w; the ROM-LQG's expected cost is within 2 %
of the full-order oracle's (whose B_w comes from finite differences in w) and below every
design that pretends the noise enters at the heaters (paired runs, the same noise)."""

import importlib.util
import json
from pathlib import Path

import numpy as np

from soc_cli import load_artifact
from tests.clirun import invoke, stderr_of, write_yaml

ROOT = Path(__file__).resolve().parents[2]

CONFIG = {
    "model": {"name": "heat1d", "params": {"n": 20, "disturbance_channels": 3}},
    "horizon": {"steps": 40},
    "noise": {"process_cov": 4.0, "measurement_cov": 0.25, "initial_cov": 0.0},
    "cost": {"hold_start": 6.0},
    "optimize": {"max_iter": 30, "ensemble_size": 16},
    "identify": {"p": 6, "q": 6},
    "evaluate": {"runs": 200, "controllers": ["closed_loop", "open_loop", "oracle"]},
}


def _bench():
    spec = importlib.util.spec_from_file_location("bench_disturbance", ROOT / "bench" / "disturbance.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_rom_lqg_with_b_w_matches_the_oracle_and_beats_pretending_the_noise_is_at_the_inputs(tmp_path):
    cfg = write_yaml(tmp_path / "dist.yaml", CONFIG)
    out = _bench().compare(cfg, tmp_path / "run", factors=(0.3, 1.0, 3.0))
    rom = load_artifact(tmp_path / "run" / "rom.h5")
    r = np.shape(rom["A"])[1]
    assert np.shape(rom["B_w"]) == (40, r, 3) and np.shape(rom["markov_w"]) == (41, 40, 5, 3)
    assert rom.attrs["markov_w_rel_error"] < 1e-4
    rows = out["controllers"]
    closed, oracle = rows["closed_loop"]["expected_cost"], rows["oracle"]["expected_cost"]
    assert closed <= 1.02 * oracle
    for name, row in rows.items():
        if name.startswith("pretend_inputs"):   # worse on the same noise, by more than 4 standard errors
            assert row["minus_closed_loop"] > 4 * row["minus_closed_loop_se"], (name, row)
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["controllers"]["closed_loop"]["expected_cost"] == closed


def test_process_cov_is_n_w_sized_with_disturbance_channels(tmp_path):
    data = {**CONFIG, "noise": {"process_cov": [1.0] * 5}}
    result = invoke("optimize", "--config", write_yaml(tmp_path / "bad.yaml", data), "--run-dir", tmp_path / "r")
    assert result.exit_code == 2
    line = stderr_of(result)
    assert "noise.process_cov" in line and "n_w = 3 disturbance channels" in line and "a list of 5" in line
