"""``cost.band_probability`` through the CLI on the tiny heat1d config: soc run plans in rounds,
every planning artifact records its round, summary.json gives the predicted in-band share beside
the measured one, a second soc run keeps the rounds' artifacts, and bad settings are one line."""

import json

import h5py
import pytest

from soc_cli.numerics.control.chance import MARGIN_Z
from soc_cli.stages import chance
from tests.clirun import invoke, stderr_of, write_yaml
from tests.tiny import tiny_config

POD = {"performance_outputs": {"kind": "pod", "modes": 4}}


def _config(tmp_path, name="c", **cost):
    data = tiny_config(identify=POD, cost={"band": 1.0, **cost},
                       evaluate={"runs": 100, "controllers": ["closed_loop", "open_loop", "oracle"]})
    return write_yaml(tmp_path / f"{name}.yaml", data)


def _attrs(path):
    with h5py.File(path, "r") as fh:
        return dict(fh.attrs)


@pytest.fixture(scope="module")
def rounds_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("chance")
    cfg = _config(tmp, band_probability=0.99)
    result = invoke("run", "--config", cfg, "--run-dir", tmp / "run")
    assert result.exit_code == 0, result.output
    return tmp, cfg, result


def test_rounds_record_their_round_and_summary_gives_the_prediction(rounds_run):
    tmp, _, result = rounds_run
    run = tmp / "run"
    rounds = {name: _attrs(run / f"{kind}.h5").get("chance_round")
              for name, kind in (("optimize", "nominal"), ("identify", "rom"), ("design", "gains"))}
    assert len(set(rounds.values())) == 1 and None not in rounds.values()
    nominal = _attrs(run / "nominal.h5")
    history = json.loads(nominal["chance_history"])
    assert len(history) == rounds["optimize"]          # the rounds before the one kept
    assert "band_probability: round 0: planning offset +0" in result.output
    summary = json.loads((run / "summary.json").read_text())
    closed = summary["controllers"]["closed_loop"]
    assert 0.0 <= closed["predicted_in_band_fraction"] <= 1.0
    assert closed["prediction_runs"] == chance.PREDICT_RUNS
    assert summary["controllers"]["oracle"]["predicted_in_band_fraction"] is not None
    assert "predicted_in_band_fraction" not in summary["controllers"]["open_loop"]
    record = summary["band_probability"]
    assert record["p"] == 0.99 and record["round"] == rounds["optimize"]
    assert record["planning_offset"] == pytest.approx(nominal["planning_offset"])
    # "met" carries the margin for the prediction's own noise: MARGIN_Z binomial standard errors at p
    need = 0.99 + MARGIN_Z * (0.99 * 0.01 / chance.PREDICT_RUNS) ** 0.5
    assert record["required"] == pytest.approx(need, rel=1e-12)
    assert record["met"] == (record["predicted_in_band_fraction"] >= need)
    assert all(r["meets"] == (r["probability"] >= need) for r in history)
    if not record["met"]:       # out of reach: one line on stderr, and a warning in summary.json
        assert stderr_of(result).count("cost.band_probability 0.99 is out of reach") == 1
        assert any("out of reach" in w for w in summary["warnings"])


def test_a_second_run_keeps_the_rounds_artifacts(rounds_run):
    tmp, cfg, _ = rounds_run
    before = {n: (tmp / "run" / n).read_bytes() for n in ("nominal.h5", "rom.h5", "gains.h5", "evaluation.h5")}
    again = invoke("run", "--config", cfg, "--run-dir", tmp / "run")
    assert again.exit_code == 0, again.output
    assert "planned in rounds for cost.band_probability" in again.output
    assert all((tmp / "run" / n).read_bytes() == b for n, b in before.items())


def test_without_band_probability_nothing_of_the_rounds(tmp_path):
    result = invoke("run", "--config", _config(tmp_path), "--run-dir", tmp_path / "run")
    assert result.exit_code == 0, result.output
    assert "chance_round" not in _attrs(tmp_path / "run" / "nominal.h5")
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert "band_probability" not in summary
    assert "predicted_in_band_fraction" not in summary["controllers"]["closed_loop"]


@pytest.mark.parametrize("cost, identify, match", [
    ({"band_probability": 1.5}, POD, "cost.band_probability"),
    ({"band_probability": 0.9, "band": None}, POD, "cost.band_probability: the task has no band"),
    ({"band_probability": 0.9}, {"performance_outputs": None}, "identify.performance_outputs"),
    ({"band_probability": 0.9, "band_offsets": "per_region"}, POD, "cost.band_offsets"),
])
def test_bad_settings_are_one_line(tmp_path, cost, identify, match):
    data = tiny_config(identify=identify, cost={"band": 1.0, **cost})
    result = invoke("run", "--config", write_yaml(tmp_path / "bad.yaml", data), "--run-dir", tmp_path / "run")
    assert result.exit_code == 2
    err = stderr_of(result).strip()
    assert match in err and len(err.splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "run").exists()
