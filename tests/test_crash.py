"""A real soc killed (SIGKILL) at chosen points of a publication never leaves a mixed set.

``python -m soc_cli`` runs in a subprocess over a run directory that holds a complete run; the
environment variable ``SOC_TEST_KILL_AT`` (checked at the publish points of
:mod:`soc_cli.rundir`, inert otherwise) makes it kill itself there. Before the journal is
written nothing of the new set is visible; after it, a reader refuses the half-published set
and the next writer finishes it, so the set is always whole: evaluation.h5, summary.json,
report.md and the figures of one evaluation.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from soc_cli.artifacts import file_sha256, read_artifact
from tests.clirun import copy_of, finished_run, invoke, stderr_of, write_yaml
from tests.tiny import tiny_config

ROOT = Path(__file__).resolve().parents[1]
TINY = tiny_config(evaluate={"runs": 20})
FIGURES = tiny_config(evaluate={"runs": 20, "figures": True})


def soc(*args, kill_at: str | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
    """``python -m soc_cli ARGS`` in a child process (killed at ``kill_at``)."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    env.pop("SOC_TEST_KILL_AT", None)
    if kill_at is not None:
        env["SOC_TEST_KILL_AT"] = kill_at
    return subprocess.run([sys.executable, "-m", "soc_cli", *map(str, args)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> tuple[Path, Path]:
    return finished_run(tmp_path_factory.mktemp("crash"), TINY)


@pytest.fixture
def run_copy(base, tmp_path) -> tuple[Path, Path]:
    return copy_of(base, tmp_path)


def _set(run: Path) -> dict[str, str]:
    """Every published file of evaluate's set and its sha256."""
    names = ["evaluation.h5", "summary.json", "report.md", *(f"figures/{p.name}" for p in (run / "figures").glob("*.png"))]
    return {n: file_sha256(run / n) for n in names if (run / n).is_file()}


def _runs(run: Path) -> tuple[int, int, str]:
    """The runs evaluation.h5 holds, those summary.json reports, and the line of report.md that says it."""
    ev = read_artifact(run / "evaluation.h5", "evaluation")
    summary = json.loads((run / "summary.json").read_text())
    report = run / "report.md"
    lines = report.read_text().splitlines() if report.is_file() else []
    line = next((ln for ln in lines if " times (seed" in ln), "")
    return int(ev.attrs["runs"]), int(summary["runs"]), line


def _leftovers(run: Path) -> list[str]:
    return [str(p.relative_to(run)) for p in run.rglob("*") if ".tmp." in p.name]


@pytest.mark.parametrize("point,figures", [("after-evaluation.h5", True), ("after-summary.json", False),
                                           ("before-manifest", False)])
def test_kill_between_renames_is_refused_by_readers_and_finished_by_the_next_writer(run_copy, tmp_path, point,
                                                                                    figures):
    cfg, run = run_copy
    if figures:     # the set with report.md and figures/ (evaluate.figures only makes evaluate stale)
        cfg = write_yaml(tmp_path / "figures.yaml", FIGURES)
    old = _set(run)
    killed = soc("evaluate", "--config", cfg, "--run-dir", run, "--runs", 40, "--quiet", kill_at=point)
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    assert _leftovers(run), "the journal and the unpublished members stay for the next writer"
    # a reader never takes a half-published set for a whole one
    for argv in (["inspect", run / "evaluation.h5"], ["inspect", run / "nominal.h5"]):
        result = invoke(*argv)
        assert result.exit_code == 2, result.output
        assert "interrupted" in stderr_of(result) and "soc report" in stderr_of(result)
    # the next writer finishes the publication first, then does its own work
    if figures:
        result = invoke("report", run)
    else:
        result = invoke("design", "--config", cfg, "--run-dir", run)
    assert result.exit_code == 0, result.output
    assert "finished publishing evaluate's outputs" in stderr_of(result)
    assert _leftovers(run) == []
    ev_runs, summary_runs, line = _runs(run)
    assert ev_runs == summary_runs == 40, (ev_runs, summary_runs)
    if figures:
        assert "run 40 times" in line, line
        assert len(list((run / "figures").glob("*.png"))) >= 5
    new = _set(run)
    assert new["evaluation.h5"] != old["evaluation.h5"] and new["summary.json"] != old["summary.json"]
    result = invoke("inspect", run / "evaluation.h5")
    assert result.exit_code == 0, result.output


@pytest.mark.parametrize("point", ["staged", "after-journal"])
def test_kill_before_the_first_rename(run_copy, point):
    """Killed with everything staged: before the journal nothing is published (the old set stays);
    after it, the publication is committed and the next writer completes it."""
    cfg, run = run_copy
    old = _set(run)
    killed = soc("evaluate", "--config", cfg, "--run-dir", run, "--runs", 40, "--quiet", kill_at=point)
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    assert _set(run) == old, "nothing of the new set is visible before the renames"
    result = invoke("run", "--config", cfg, "--run-dir", run)   # not --quiet: the repair is reported
    assert result.exit_code == 0, result.output
    assert _leftovers(run) == []
    ev_runs, summary_runs, _ = _runs(run)
    if point == "staged":      # never published: the old 20-run set, and `soc run` found it fresh
        assert _set(run) == old and ev_runs == summary_runs == 20
        assert "finished publishing" not in stderr_of(result)
    else:                      # committed: finished, then fresh (made with the recorded --runs 40)
        assert ev_runs == summary_runs == 40
        assert "finished publishing" in stderr_of(result)


def test_kill_while_optimize_publishes_keeps_the_old_nominal_and_the_chain_works(run_copy):
    cfg, run = run_copy
    good = run / "nominal.h5"
    old_bytes, old_mtime = good.read_bytes(), good.stat().st_mtime_ns
    killed = soc("optimize", "--config", cfg, "--run-dir", run, "--seed", 5, "--quiet", kill_at="staged")
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    assert good.read_bytes() == old_bytes and good.stat().st_mtime_ns == old_mtime
    assert read_artifact(good, "nominal").attrs["seed"] == 0
    assert _leftovers(run), "SIGKILL cannot clean up: the staging directory is left behind"
    result = invoke("identify", "--config", cfg, "--run-dir", run, "--quiet")
    assert result.exit_code == 0, result.output
    assert _leftovers(run) == [] and good.read_bytes() == old_bytes
    read_artifact(run / "rom.h5", "rom")


def test_the_kill_hook_is_inert_without_the_variable(run_copy):
    cfg, run = run_copy
    done = soc("design", "--config", cfg, "--run-dir", run, "--quiet")
    assert done.returncode == 0, done.stderr
    assert _leftovers(run) == []
