"""Freshness covers what made the result: the model's code, the bytes actually read, the
artifacts' own integrity; ``soc report`` checks the chain like the stages do."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from soc_cli import artifacts
from soc_cli.artifacts import file_sha256, read_artifact
from soc_cli.rundir import MANIFEST
from soc_cli.stages.model_code import model_code
from tests.clirun import invoke, stderr_of, write_yaml
from tests.tiny import tiny_config

PHYSICS = "DECAY = {decay}\n"
PLUGIN = '''\
import numpy as np

from physics import DECAY


class Chain:
    n_x, n_u, n_y, dt = 4, 1, 2, 0.1

    def initial_state(self):
        return np.zeros(4)

    def step(self, x, u, k):
        return DECAY * x + u[:, :1] * np.array([1.0, 0.5, 0.2, 0.1])

    def observe(self, x):
        return np.ascontiguousarray(x[:, :2])


def make():
    return Chain()
'''


def _plugin_config(tmp_path: Path) -> Path:
    (tmp_path / "physics.py").write_text(PHYSICS.format(decay=0.9))
    (tmp_path / "plug.py").write_text(PLUGIN)
    (tmp_path / "unrelated.py").write_text("X = 1\n")
    data = tiny_config()
    data["model"] = {"factory": "plug.py:make"}
    data["horizon"] = {"steps": 12}
    data["cost"] = {}
    data["noise"] = {"process_cov": 0.01, "measurement_cov": 0.01, "initial_cov": 0.0}
    data["identify"] = {"impulse": 0.01, "p": 2, "q": 2}
    return write_yaml(tmp_path / "plugin.yaml", data)


def test_the_model_code_is_hashed_with_its_sibling_imports(tmp_path):
    cfg = _plugin_config(tmp_path)
    code = model_code({"factory": "plug.py:make"}, str(tmp_path))
    assert set(code) == {"plug.py", "physics.py"}     # not unrelated.py: plug.py does not import it
    assert code["physics.py"] == file_sha256(tmp_path / "physics.py")
    run = tmp_path / "run"
    assert invoke("run", "--config", cfg, "--run-dir", run, "--quiet").exit_code == 0
    for name in ("nominal.h5", "rom.h5", "gains.h5", "evaluation.h5"):
        with h5py.File(run / name, "r") as fh:
            assert json.loads(fh.attrs["model_sha256"]) == code, name


def test_editing_a_plugin_file_makes_the_chain_stale_naming_it(tmp_path):
    cfg = _plugin_config(tmp_path)
    run = tmp_path / "run"
    assert invoke("run", "--config", cfg, "--run-dir", run, "--quiet").exit_code == 0
    (tmp_path / "unrelated.py").write_text("X = 2\n")          # not part of the model: still fresh
    result = invoke("run", "--config", cfg, "--run-dir", run, "--quiet")
    assert result.exit_code == 0 and result.output.count("fresh, skipped") == 4, result.output
    (tmp_path / "physics.py").write_text(PHYSICS.format(decay=0.8))
    result = invoke("identify", "--config", cfg, "--run-dir", run, "--quiet")
    assert result.exit_code == 2
    line = stderr_of(result).strip()
    assert "nominal.h5: stale — model file physics.py changed since it was made" in line, line
    assert "--force" in line
    forced = invoke("identify", "--config", cfg, "--run-dir", run, "--force")
    assert forced.exit_code == 0, forced.output
    assert "model file physics.py changed" in stderr_of(forced) and "--force: using it anyway" in stderr_of(forced)
    result = invoke("run", "--config", cfg, "--run-dir", run, "--quiet")   # reruns every stage
    assert result.exit_code == 0 and "fresh, skipped" not in result.output, result.output


def test_a_command_models_program_file_is_hashed(tmp_path):
    child = tmp_path / "child.py"
    child.write_text("print('hello')\n")
    code = model_code({"command": ["python3", "child.py", "--fast"]}, str(tmp_path))
    assert code == {"child.py": file_sha256(child)}
    assert model_code({"name": "heat1d"}, None) == {"soc_cli": "version " + __import__("soc_cli").__version__}


def test_artifacts_made_before_the_code_was_recorded_stay_fresh(tmp_path, monkeypatch):
    """No model_sha256 attribute and no manifest.json (a run directory of an older soc): not
    recorded, so nothing to compare: fresh."""
    import soc_cli.stages.common as common
    import soc_cli.stages.pipeline as pipeline

    cfg = write_yaml(tmp_path / "tiny.yaml", tiny_config())
    run = tmp_path / "run"
    with monkeypatch.context() as m:
        m.setattr(common, "model_code", lambda spec, base: None)
        m.setattr(pipeline, "model_code", lambda spec, base: None)
        assert invoke("run", "--config", cfg, "--run-dir", run, "--quiet").exit_code == 0
    with h5py.File(run / "nominal.h5", "r") as fh:
        assert "model_sha256" not in fh.attrs
    (run / MANIFEST).unlink()
    result = invoke("run", "--config", cfg, "--run-dir", run, "--quiet")
    assert result.exit_code == 0 and result.output.count("fresh, skipped") == 4, result.output


@pytest.fixture
def full_run(tmp_path) -> tuple[Path, Path]:
    cfg = write_yaml(tmp_path / "tiny.yaml", tiny_config())
    run = tmp_path / "run"
    assert invoke("run", "--config", cfg, "--run-dir", run, "--quiet").exit_code == 0
    return cfg, run


@pytest.mark.parametrize("aside", [False, True])     # True: hashed on a second thread while read
def test_a_flipped_value_inside_a_dataset_is_exit_2_naming_file_and_dataset(full_run, monkeypatch, aside):
    cfg, run = full_run
    if aside:
        monkeypatch.setattr(artifacts, "_HASH_ASIDE_BYTES", 0)
        monkeypatch.setattr(artifacts, "_FAULT_ASIDE_BYTES", 0)
    with h5py.File(run / "nominal.h5", "r+") as fh:
        fh["u"][7] = 1e6                                       # in place: shapes, dtype and dims unchanged
    before = {p.name: file_sha256(p) for p in run.glob("*.h5")}
    for argv in (["identify", "--config", cfg, "--run-dir", run, "--quiet"],
                 ["run", "--config", cfg, "--run-dir", run, "--quiet"],
                 ["inspect", run / "nominal.h5"], ["report", run]):
        result = invoke(*argv)
        assert result.exit_code == 2, (argv, result.output)
        line = stderr_of(result).strip()
        assert f"{run / 'nominal.h5'}: dataset 'u' does not match its checksum" in line, (argv, line)
    assert {p.name: file_sha256(p) for p in run.glob("*.h5")} == before


def test_a_file_replaced_outside_soc_is_stale_and_force_accepts_it(full_run, tmp_path):
    """A valid nominal.h5 put there by another program (not the one soc published): stale,
    named; --force goes on."""
    cfg, run = full_run
    other = tmp_path / "other"
    # made with --seed 3: fresh for its config (the override is recorded), but not the file published here
    assert invoke("optimize", "--config", cfg, "--run-dir", other, "--quiet", "--seed", "3").exit_code == 0
    shutil.copyfile(other / "nominal.h5", run / "nominal.h5")
    result = invoke("design", "--config", cfg, "--run-dir", run, "--quiet")
    assert result.exit_code == 2
    assert f"{run / 'nominal.h5'}: stale — it is not the nominal.h5 soc published here" in stderr_of(result)
    assert invoke("identify", "--config", cfg, "--run-dir", run, "--quiet", "--force").exit_code == 0


def test_the_provenance_records_the_bytes_read_and_a_swap_during_the_stage_is_refused(full_run, tmp_path,
                                                                                     monkeypatch):
    cfg, run = full_run
    rom = read_artifact(run / "rom.h5", "rom")
    assert rom.upstream["nominal.h5"] == file_sha256(run / "nominal.h5")
    other = tmp_path / "other"
    assert invoke("optimize", "--config", cfg, "--run-dir", other, "--quiet", "--seed", "9").exit_code == 0

    import soc_cli.stages.common as common

    real = common.check_chain

    def swap_after_checking(*args, **kwargs):
        out = real(*args, **kwargs)
        shutil.copyfile(other / "nominal.h5", run / ".swap")
        os.replace(run / ".swap", run / "nominal.h5")         # a program that ignores the lock
        return out

    monkeypatch.setattr(common, "check_chain", swap_after_checking)
    before = file_sha256(run / "rom.h5")
    result = invoke("identify", "--config", cfg, "--run-dir", run, "--quiet")
    assert result.exit_code == 2
    assert "nominal.h5: changed while soc identify ran" in stderr_of(result)
    assert file_sha256(run / "rom.h5") == before


def test_report_checks_the_chain_and_trusts_evaluation_h5_over_summary_json(full_run, tmp_path):
    cfg, run = full_run
    (run / "summary.json").write_text('{"runs": 999, "controllers": {}}')   # a stale copy
    result = invoke("report", run)
    assert result.exit_code == 0, result.output
    assert "run 50 times" in (run / "report.md").read_text()
    other = tmp_path / "other"
    assert invoke("optimize", "--config", cfg, "--run-dir", other, "--quiet", "--seed", "4").exit_code == 0
    shutil.copyfile(other / "nominal.h5", run / "nominal.h5")  # another run's nominal
    before = (run / "report.md").read_bytes()
    result = invoke("report", run)
    assert result.exit_code == 2
    assert "made from another nominal.h5 than the one in" in stderr_of(result)
    assert (run / "report.md").read_bytes() == before


def test_old_artifacts_without_checksums_are_read(tmp_path):
    """An artifact written before checksums (no sha256 attributes): not recorded, read as before."""
    from tests.test_artifacts import _gains

    path = tmp_path / "gains.h5"
    with h5py.File(path, "w") as fh:
        fh.attrs.update({"schema": "soc/gains/1", "config_yaml": "a: 1\n", "config_sha256": "0" * 64})
        for name, (array, dims) in _gains().items():
            fh[name] = array
            fh[name].attrs["dims"] = dims
    art = read_artifact(path, "gains")
    np.testing.assert_array_equal(art["L"], _gains()["L"][0])
    with h5py.File(path, "r+") as fh:       # and one that claims checksums must have them all
        fh.attrs["dataset_checksums"] = "sha256"
    with pytest.raises(Exception, match="has no checksum"):
        read_artifact(path, "gains")
