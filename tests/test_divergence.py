"""A Monte Carlo run that diverges stops evaluate with one line naming the controller, the run and
the step (issue 18 §5); summary.json is strict JSON."""

import json
import math

import numpy as np
import pytest

from soc_cli.artifacts import read_artifact
from soc_cli.numerics.simulation.montecarlo import RunNoise
from soc_cli.stages.evaluate import strict_json
from tests.plugins.report_models import Overflows
from tests.clirun import invoke, stderr_of, write_yaml


def _config(tmp_path, controllers, nan=False):
    model = {"factory": "tests.plugins.report_models:overflows"}
    if nan:
        model["params"] = {"nan": True}
    return write_yaml(tmp_path / "overflow.yaml", {
        "model": model,
        "horizon": {"steps": 30},
        "noise": {"process_cov": 0.01, "measurement_cov": 1.0e-4, "initial_cov": 0.0},
        "optimize": {"max_iter": 10, "ensemble_size": 10, "initial_control": -0.2},
        "identify": {"p": 3, "q": 3},
        "evaluate": {"runs": 100, "controllers": controllers, "figures": False, "batch_size": 100},
    })


def _strict(text):
    def refuse(name):
        raise ValueError(f"not strict JSON: {name}")
    return json.loads(text, parse_constant=refuse)


@pytest.mark.parametrize("nan, cause", [
    (False, "the realized cost is not finite (the state reached |x| = "),    # finite states, cost overflows
    (True, "returned non-finite values"),                                    # the model's NaN
])
def test_a_diverging_controller_is_named_with_its_run_and_step(tmp_path, nan, cause):
    """The unstable chain under the process noise: the feedback holds it, the open loop drifts
    past |x| = 10, where the model blows up."""
    result = invoke("run", "--config", _config(tmp_path, ["closed_loop", "open_loop"], nan), "--run-dir",
                    tmp_path / "run", "--quiet")
    assert result.exit_code == 2, result.output
    err = stderr_of(result).strip().splitlines()
    assert len(err) == 1 and "Traceback" not in stderr_of(result), err
    line = err[0]
    assert line.startswith("soc run: error: evaluate: controller open_loop: run ")
    assert " at step k = " in line and cause in line
    # the run and step it names: the open loop's runs replayed here on the model itself (one
    # batch of 100 runs: the earliest step at which any run diverges, the first run to do so)
    run, k = int(line.split(": run ")[1].split()[0]), int(line.split("at step k = ")[1].split(",")[0])
    u_nom = read_artifact(tmp_path / "run" / "nominal.h5", "nominal")["u"]
    noise = RunNoise.draw(1, 0, 100, 100, 30, np.zeros(1), np.array([[0.1]]), np.array([[0.01]]))
    model = Overflows(nan=nan)
    x = np.ones((100, 1))
    first = np.full(100, 10**6)
    for j in range(30):
        x = model.step(x, u_nom[j] + noise.w[j], j)
        with np.errstate(over="ignore", invalid="ignore"):
            bad = ~np.isfinite((x[:, 0] - 1.0) ** 2)
        first[bad & (first > j + 1)] = j + 1
    assert first.min() <= 30
    assert (run, k) == (int(np.argmin(first)), int(first.min()))
    assert not (tmp_path / "run" / "evaluation.h5").exists() and not (tmp_path / "run" / "summary.json").exists()


def test_the_controller_that_holds_it_is_evaluated_and_summary_json_is_strict(tmp_path):
    result = invoke("run", "--config", _config(tmp_path, ["closed_loop"]), "--run-dir", tmp_path / "run")
    assert result.exit_code == 0, result.output
    summary = _strict((tmp_path / "run" / "summary.json").read_text())
    assert math.isfinite(summary["controllers"]["closed_loop"]["expected_cost"])
    assert summary["warnings"] == [] and summary["nominal_misses_band"] is None     # no band: nothing to miss


def test_strict_json_has_nulls_where_a_value_is_undefined():
    value = {"a": float("nan"), "b": [1.0, float("inf"), np.float64(-np.inf), np.float32(2.5)],
             "c": {"d": np.int64(3), "e": np.bool_(True), "f": np.array([np.nan, 1.0])}, "g": None, "h": "x"}
    out = strict_json(value)
    assert out == {"a": None, "b": [1.0, None, None, 2.5], "c": {"d": 3, "e": True, "f": [None, 1.0]},
                   "g": None, "h": "x"}
    _strict(json.dumps(out, allow_nan=False))
