"""Progress off a terminal: a line per optimizer iteration with its cost (issue 17 §1.10)."""

import io
import re

import h5py

from soc_cli import load_config
from soc_cli.progress import Progress
from soc_cli.stages import optimize
from tests.clirun import write_yaml


def test_a_task_of_iterations_writes_a_line_per_update():
    out = io.StringIO()
    progress = Progress(stream=out, min_s=0.0)
    assert not progress.tty
    task = progress.task("optimize", 30, each=True)
    for it in range(4):
        task.update(it, f"cost {10.0 / (it + 1):g}")
    task.close()
    lines = out.getvalue().splitlines()
    assert [line.split(" (")[0] for line in lines] == [f"optimize: {it}/30" for it in range(4)]
    assert [line.split(") ")[1] for line in lines] == ["cost 10", "cost 5", "cost 3.33333", "cost 2.5"]


def test_a_task_of_many_steps_stays_sparse_and_closes_with_its_last_update():
    out = io.StringIO()
    task = Progress(stream=out).task("closed_loop", 1000)
    for done in range(50, 1000, 50):
        task.update(done)
    task.close()
    lines = out.getvalue().splitlines()
    assert len(lines) == 2 and lines[0].startswith("closed_loop: 50/1000") and lines[1].startswith("closed_loop: 950/1000")


def test_a_rate_limited_iteration_line_is_written_at_close():
    out = io.StringIO()
    task = Progress(stream=out, min_s=3600.0).task("optimize", 30, each=True)
    task.update(0, "cost 9")
    task.update(1, "cost 4")
    assert len(out.getvalue().splitlines()) == 1
    task.close()
    assert out.getvalue().splitlines()[-1].endswith(") cost 4")


def test_optimize_writes_every_iteration_and_its_cost_to_a_log(tmp_path):
    cfg_path = write_yaml(tmp_path / "sf.yaml", {
        "model": {"factory": "tests.plugins.report_models:small_field"}, "horizon": {"steps": 60},
        "noise": {"process_cov": 1.0e-4, "measurement_cov": 1.0e-6, "initial_cov": 0.0},
        "optimize": {"method": "lbfgsb", "max_iter": 30, "ensemble_size": 10},
    })
    out = io.StringIO()
    optimize.run(load_config(cfg_path), tmp_path / "run", progress=Progress(stream=out, min_s=0.0))
    lines = [line for line in out.getvalue().splitlines() if line.startswith("optimize: ")]
    with h5py.File(tmp_path / "run" / "nominal.h5", "r") as fh:
        history, iterations = fh["cost_history"][()], int(fh.attrs["iterations"])
        converged, message = bool(fh.attrs["converged"]), fh.attrs["message"]
    assert iterations >= 3
    seen = {}
    for line in lines:
        m = re.match(r"optimize: (\d+)/30 \([\d.]+s\) cost ([-+.e\d]+)", line)
        assert m, line
        seen.setdefault(int(m.group(1)), float(m.group(2)))
    assert sorted(seen) == list(range(iterations + 1))
    for it, cost in seen.items():
        assert abs(cost - history[it]) <= 1e-5 * abs(history[it])       # 6 significant digits
    assert lines[-1].endswith("converged" if converged else message)
