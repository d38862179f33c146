"""Every way a user can get it wrong: exit 2, one or two lines naming the culprit, nothing touched.

A table of cases. Each case copies a complete, fresh run directory of a tiny config, damages
the config, the command line or an artifact, runs one ``soc`` command through click's
CliRunner and checks the contract of docs/cli.md "Errors and exit codes":

- exit code 2;
- one or two non-empty lines on stderr, naming the file / key / dataset / time step;
- no traceback;
- every file that was in the run directory is unchanged (sha256 and mtime), no temporary left;
- settings that cannot work together are refused before the expensive work: for cases on the
  built-in heat1d model no model step is taken at all (``Heat1D.step`` is counted).
"""

from __future__ import annotations

import copy
import hashlib
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import h5py
import numpy as np
import pytest
import yaml

from tests import clirun
from tests.clirun import stderr_of, write_yaml
from tests.tiny import tiny_config
from soc_cli.models.heat1d import Heat1D

TINY: dict[str, Any] = tiny_config()
# heat1d with n = 10: n_x = 10, n_u = n_y = 5.
N_U = N_Y = 5

PLUGIN_MODEL = {"factory": "tests.plugins.linear:make_model", "params": {"n": 6}}

ARTIFACTS = ("nominal.h5", "rom.h5", "gains.h5", "evaluation.h5", "summary.json")


def invoke(args: list[Any]):
    return clirun.invoke(*args)


@pytest.fixture(scope="module")
def base_run(tmp_path_factory) -> Path:
    """A complete, fresh run directory of TINY (all four stages)."""
    root = tmp_path_factory.mktemp("base")
    cfg = write_yaml(root / "tiny.yaml", TINY)
    run_dir = root / "run"
    result = invoke(["run", "--config", cfg, "--run-dir", run_dir, "--quiet"])
    assert result.exit_code == 0, result.output
    for name in ARTIFACTS:
        assert (run_dir / name).is_file(), name
    return run_dir


def snapshot(directory: Path) -> dict[str, tuple[str, int]]:
    out = {}
    for p in sorted(directory.rglob("*")):
        if p.is_file():
            out[str(p.relative_to(directory))] = (hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns)
    return out


# --- damage helpers: config edits ----------------------------------------------------------


def setkey(dotted: str, value: Any) -> Callable[[dict], None]:
    """Set ``a.b.c`` in the config dict (creating sections as needed)."""

    def edit(data: dict) -> None:
        *parents, last = dotted.split(".")
        node = data
        for part in parents:
            node = node.setdefault(part, {})
        node[last] = value

    return edit


def edits(*fns: Callable[[dict], None]) -> Callable[[dict], None]:
    def edit(data: dict) -> None:
        for fn in fns:
            fn(data)

    return edit


def plugin(factory: str, **params) -> Callable[[dict], None]:
    """Replace the model by a plugin factory of tests/plugins/linear.py."""

    def edit(data: dict) -> None:
        data["model"] = {"factory": f"tests.plugins.linear:{factory}", "params": params or {"n": 6}}
        data["horizon"] = {"steps": 12}
        data["cost"] = {}
        data["noise"] = {"process_cov": 0.01, "measurement_cov": 0.01, "initial_cov": 0.0}

    return edit


def eye(n: int, **entries: float) -> list[list[float]]:
    m = [[1.0 if i == j else 0.0 for j in range(n)] for i in range(n)]
    for key, value in entries.items():  # "i_j": value
        i, j = map(int, key[1:].split("_"))
        m[i][j] = value
    return m


# --- damage helpers: artifacts (run_dir, tmp_path) --------------------------------------------


def rm(name: str):
    def damage(run: Path, tmp: Path) -> None:
        (run / name).unlink()

    return damage


def truncate(name: str):
    def damage(run: Path, tmp: Path) -> None:
        data = (run / name).read_bytes()
        (run / name).write_bytes(data[: len(data) // 2])

    return damage


def text(name: str, content: str = "this is not HDF5\n"):
    def damage(run: Path, tmp: Path) -> None:
        (run / name).write_text(content)

    return damage


def copy_over(src: str, dst: str):
    def damage(run: Path, tmp: Path) -> None:
        shutil.copyfile(run / src, run / dst)

    return damage


def set_attr(name: str, key: str, value: Any):
    def damage(run: Path, tmp: Path) -> None:
        with h5py.File(run / name, "r+") as fh:
            fh.attrs[key] = value

    return damage


def del_dataset(name: str, dataset: str):
    def damage(run: Path, tmp: Path) -> None:
        with h5py.File(run / name, "r+") as fh:
            del fh[dataset]

    return damage


def rerun(*args: str):
    """Re-run a stage on the copy with TINY (e.g. optimize with another --seed)."""

    def damage(run: Path, tmp: Path) -> None:
        cfg = write_yaml(tmp / "tiny_again.yaml", TINY)
        result = invoke([*args, "--config", cfg, "--run-dir", run, "--quiet"])
        assert result.exit_code == 0, result.output

    return damage


def replace_dataset(name: str, dataset: str, fn: Callable[[Any], Any]):
    """Rewrite one dataset (keeping its dims attribute): a valid HDF5 file with corrupt content."""

    def damage(run: Path, tmp: Path) -> None:
        with h5py.File(run / name, "r+") as fh:
            old, dims = fh[dataset][()], fh[dataset].attrs["dims"]
            del fh[dataset]
            fh[dataset] = fn(old)
            fh[dataset].attrs["dims"] = dims

    return damage


def set_dims(name: str, dataset: str, dims: str):
    def damage(run: Path, tmp: Path) -> None:
        with h5py.File(run / name, "r+") as fh:
            fh[dataset].attrs["dims"] = dims

    return damage


def del_attr(name: str, key: str):
    def damage(run: Path, tmp: Path) -> None:
        with h5py.File(run / name, "r+") as fh:
            del fh.attrs[key]

    return damage


def foreign_h5(name: str):
    def damage(run: Path, tmp: Path) -> None:
        with h5py.File(run / name, "w") as fh:
            fh.attrs["schema"] = "someone/else/1"
            fh["data"] = [1.0, 2.0]

    return damage


# --- the table -------------------------------------------------------------------------------


@dataclass
class Case:
    id: str
    command: str                       # optimize | identify | design | evaluate | run | inspect
    fragments: tuple[str, ...]         # must all appear on stderr
    config: Callable[[dict], None] | None = None   # edit of TINY
    raw_config: str | bytes | None = None   # the config file's content instead of TINY
    damage: Callable[[Path, Path], None] | None = None
    extra: tuple[str, ...] = ()        # more command-line arguments
    argv: Callable[[Path, Path, Path], list] | None = None   # (cfg, run, tmp) -> full argv
    no_model_steps: bool = True        # heat1d must not be stepped at all
    max_seconds: float = 20.0
    read_only_run_dir: bool = False    # chmod 0o500 the run directory (skipped where that is not enforced)
    xfail: str | None = None


C = Case
CASES: list[Case] = [
    # --- the config file itself ---------------------------------------------------------------
    C("config-missing", "optimize", ("nope.yaml", "not found"),
      argv=lambda cfg, run, tmp: ["optimize", "--config", tmp / "nope.yaml", "--run-dir", run, "--quiet"]),
    C("config-empty", "identify", ("cfg.yaml", "empty"), raw_config=""),
    C("config-not-yaml", "design", ("cfg.yaml", "YAML"), raw_config="a: [\n"),
    C("config-top-level-list", "evaluate", ("cfg.yaml", "mapping"), raw_config="- model\n- horizon\n"),
    C("config-is-directory", "run", ("--config", "directory"),
      argv=lambda cfg, run, tmp: ["run", "--config", tmp, "--run-dir", run, "--quiet"]),
    C("config-binary", "optimize", ("cfg.yaml", "cannot read"), raw_config=b"\xff\xfe\x00garbage\x80"),
    C("config-duplicate-key", "optimize", ("horizon",),
      raw_config=yaml.safe_dump(TINY, sort_keys=False) + "horizon:\n  steps: 12\n"),
    C("config-unknown-section", "optimize", ("modle", "did you mean 'model'"), config=setkey("modle.name", "heat1d")),
    # --- unknown / misspelled keys, one per section ----------------------------------------------
    C("key-model", "optimize", ("model.nme:", "did you mean 'name'"), config=setkey("model.nme", "heat1d")),
    C("key-horizon", "identify", ("horizon.step:", "did you mean 'steps'"), config=setkey("horizon.step", 16)),
    C("key-noise", "design", ("noise.process_covariance:", "process_cov"), config=setkey("noise.process_covariance", 1.0)),
    C("key-cost", "evaluate", ("cost.targett:", "did you mean 'target'"), config=setkey("cost.targett", 150.0)),
    C("key-optimize", "run", ("optimize.max_iters:", "did you mean 'max_iter'"), config=setkey("optimize.max_iters", 3)),
    C("key-identify", "identify", ("identify.orderr:", "did you mean 'order'"), config=setkey("identify.orderr", 3)),
    C("key-design", "design", ("design.control_weights:", "did you mean 'control_weight'"),
      config=setkey("design.control_weights", 1.0)),
    C("key-evaluate", "evaluate", ("evaluate.run:", "did you mean 'runs'"), config=setkey("evaluate.run", 10)),
    C("key-executor", "optimize", ("executor.knd:", "did you mean 'kind'"), config=setkey("executor.knd", "local")),
    # --- wrong types ---------------------------------------------------------------------------
    C("type-steps-str", "optimize", ("horizon.steps", "ten"), config=setkey("horizon.steps", "ten")),
    C("type-ensemble-float", "optimize", ("optimize.ensemble_size", "2.5"), config=setkey("optimize.ensemble_size", 2.5)),
    C("type-impulse-str", "identify", ("identify.impulse", "big"), config=setkey("identify.impulse", "big")),
    C("type-controllers-str", "evaluate", ("evaluate.controllers",), config=setkey("evaluate.controllers", "closed_loop")),
    C("type-figures-str", "evaluate", ("evaluate.figures", "yes"), config=setkey("evaluate.figures", "yes")),
    C("type-order-float", "identify", ("identify.order",), config=setkey("identify.order", 2.5)),
    C("type-seed-bool", "optimize", ("optimize.seed",), config=setkey("optimize.seed", True)),
    # --- out of range --------------------------------------------------------------------------
    C("range-steps-0", "optimize", ("horizon.steps", "0"), config=setkey("horizon.steps", 0)),
    C("range-steps-1", "optimize", ("horizon.steps",),
      config=edits(setkey("horizon.steps", 1), setkey("cost.hold_start", 0.0))),
    C("range-steps-2-default-knots", "run", ("optimize.knot_spacing", "horizon.steps"),
      config=edits(setkey("horizon.steps", 2), setkey("cost.hold_start", 0.0))),
    C("range-p-neg", "identify", ("identify.p", "-3"), config=setkey("identify.p", -3)),
    C("range-q-0", "identify", ("identify.q", "0"), config=setkey("identify.q", 0)),
    C("range-q-above-horizon", "identify", ("identify.q",), config=setkey("identify.q", 17)),
    C("range-ensemble-1", "optimize", ("optimize.ensemble_size", "1"), config=setkey("optimize.ensemble_size", 1)),
    C("range-impulse-0", "identify", ("identify.impulse", "0"), config=setkey("identify.impulse", 0)),
    C("range-rank-tol-2", "identify", ("identify.rank_tol", "2"), config=setkey("identify.rank_tol", 2)),
    C("range-runs-0", "evaluate", ("evaluate.runs", "0"), config=setkey("evaluate.runs", 0)),
    C("range-max-iter-neg", "optimize", ("optimize.max_iter", "-1"), config=setkey("optimize.max_iter", -1)),
    C("range-fd-step-neg", "optimize", ("optimize.fd_step", "-0.001"), config=setkey("optimize.fd_step", -1e-3)),
    C("range-design-initial-cov-neg", "design", ("design.initial_cov",), config=setkey("design.initial_cov", -1.0)),
    # --- non-finite ----------------------------------------------------------------------------
    C("nan-impulse", "identify", ("identify.impulse", "nan"), config=setkey("identify.impulse", float("nan"))),
    C("inf-process-cov", "optimize", ("noise.process_cov", "inf"), config=setkey("noise.process_cov", float("inf"))),
    C("neg-inf-cost-target", "optimize", ("cost.target", "inf"), config=setkey("cost.target", float("-inf"))),
    C("nan-in-process-cov-list", "design", ("noise.process_cov", "finite"),
      config=setkey("noise.process_cov", [1.0, float("nan"), 1.0, 1.0, 1.0])),
    # --- covariances and weights ------------------------------------------------------------------
    C("process-cov-list-of-3", "optimize", ("noise.process_cov", "5"), config=setkey("noise.process_cov", [1.0, 1.0, 1.0])),
    C("process-cov-list-of-3-design", "design", ("noise.process_cov", "5"), config=setkey("noise.process_cov", [1.0, 1.0, 1.0])),
    C("measurement-cov-2x2", "optimize", ("noise.measurement_cov", "5"),
      config=setkey("noise.measurement_cov", [[1.0, 0.0], [0.0, 1.0]])),
    C("initial-cov-wrong-length", "optimize", ("noise.initial_cov", "10"), config=setkey("noise.initial_cov", [1.0, 1.0, 1.0])),
    C("initial-cov-negative", "optimize", ("noise.initial_cov",), config=setkey("noise.initial_cov", -1.0)),
    C("process-cov-not-symmetric", "optimize", ("noise.process_cov", "symmetric"),
      config=setkey("noise.process_cov", eye(5, m0_1=0.5))),
    C("process-cov-negative-diagonal", "optimize", ("noise.process_cov", "semi-definite"),
      config=setkey("noise.process_cov", [1.0, 1.0, -1.0, 1.0, 1.0])),
    C("measurement-cov-indefinite", "design", ("noise.measurement_cov", "definite"),
      config=setkey("noise.measurement_cov", eye(5, m0_1=2.0, m1_0=2.0))),
    C("output-weight-indefinite", "design", ("design.output_weight", "semi-definite"),
      config=setkey("design.output_weight", eye(5, m3_4=3.0, m4_3=3.0))),
    C("control-weight-0", "design", ("design.control_weight", "positive definite"), config=setkey("design.control_weight", 0.0)),
    C("terminal-weight-ragged", "design", ("design.terminal_weight",),
      config=setkey("design.terminal_weight", [[1.0, 0.0], [0.0]])),
    C("measurement-cov-0-design", "design", ("noise.measurement_cov", "positive definite"),
      config=setkey("noise.measurement_cov", 0.0)),
    C("max-lag-below-window", "identify", ("identify.max_lag", "p + q - 1"), config=setkey("identify.max_lag", 2)),
    C("max-lag-not-int", "identify", ("identify.max_lag", "auto"), config=setkey("identify.max_lag", "long")),
    C("control-weight-0-evaluate", "evaluate", ("design.control_weight", "positive definite"),
      # gains.h5 is stale too, but the bad value is named first (it needs no artifact)
      config=setkey("design.control_weight", 0.0)),
    # --- the model section ----------------------------------------------------------------------
    C("model-unknown-name", "optimize", ("model.name", "heat9d"), config=setkey("model.name", "heat9d")),
    C("model-name-and-factory", "optimize", ("model", "factory"),
      config=setkey("model.factory", "tests.plugins.linear:make_model")),
    C("model-factory-no-colon", "optimize", ("model", "factory", "package.module:callable", "tests.plugins.linear.make_model"),
      config=lambda d: d.update(model={"factory": "tests.plugins.linear.make_model"})),
    C("model-factory-not-importable", "optimize", ("model.factory", "tests.plugins.nowhere"),
      config=lambda d: d.update(model={"factory": "tests.plugins.nowhere:make"})),
    C("model-factory-attribute-missing", "optimize", ("model.factory", "no_such_factory"),
      config=lambda d: d.update(model={"factory": "tests.plugins.linear:no_such_factory"})),
    C("model-factory-not-callable", "optimize", ("not_callable",),
      config=lambda d: d.update(model={"factory": "tests.plugins.linear:not_callable"})),
    C("model-factory-not-a-model", "optimize", ("n_x",), config=plugin("not_a_model")),
    C("model-factory-raises", "optimize", ("licence server unreachable",), config=plugin("constructor_fails")),
    C("model-factory-bad-params", "optimize", ("colour",),
      config=lambda d: d.update(model={**PLUGIN_MODEL, "params": {"colour": "red"}})),
    C("heat1d-params-unknown-key", "optimize", ("model.params", "foo"), config=setkey("model.params.foo", 1)),
    C("heat1d-params-n-2", "optimize", ("model.params.n", "2"), config=setkey("model.params.n", 2)),
    C("heat1d-params-heater-out-of-range", "optimize", ("model.params.heater_nodes", "12"),
      config=setkey("model.params.heater_nodes", [1, 5, 12])),
    C("heat1d-params-negative-dt", "optimize", ("model.params.dt",), config=setkey("model.params.dt", -0.25)),
    C("heat1d-params-length-str", "optimize", ("model.params.length", "long"),
      config=setkey("model.params.length", "long")),
    C("heat1d-params-heater-nodes-int", "optimize", ("model.params.heater_nodes",),
      config=setkey("model.params.heater_nodes", 3)),
    C("heat1d-params-n-float", "optimize", ("model.params.n", "10.0"), config=setkey("model.params.n", 10.0)),
    C("model-params-not-mapping", "optimize", ("model.params",), config=setkey("model.params", [1, 2])),
    # --- names from a fixed list -------------------------------------------------------------------
    C("optimize-method-unknown", "optimize", ("optimize.method", "newton"), config=setkey("optimize.method", "newton")),
    C("identify-difference-unknown", "identify", ("identify.difference", "backward"),
      config=setkey("identify.difference", "backward")),
    C("evaluate-controller-unknown", "evaluate", ("evaluate.controllers", "lqr_magic"),
      config=setkey("evaluate.controllers", ["closed_loop", "lqr_magic"])),
    C("evaluate-controllers-duplicated", "evaluate", ("evaluate.controllers", "twice"),
      config=setkey("evaluate.controllers", ["closed_loop", "open_loop", "closed_loop"])),
    C("evaluate-controllers-empty", "evaluate", ("evaluate.controllers",), config=setkey("evaluate.controllers", [])),
    C("executor-kind-unknown", "run", ("executor.kind", "did you mean 'dask'"), config=setkey("executor.kind", "dsk")),
    C("executor-workers-local", "run", ("executor.workers", "only for kind processes or dask"),
      config=setkey("executor.workers", 2)),
    C("executor-address-processes", "run", ("executor.address", "only for kind dask"),
      config=edits(setkey("executor.kind", "processes"), setkey("executor.address", "tcp://127.0.0.1:8786"))),
    C("identify-order-word", "identify", ("identify.order", "max"), config=setkey("identify.order", "max")),
    # --- settings that cannot work together ---------------------------------------------------------
    C("cost-u-lower-above-upper", "optimize", ("cost.u_lower", "cost.u_upper"),
      config=edits(setkey("cost.u_lower", 5.0), setkey("cost.u_upper", 1.0))),
    C("cost-u-lower-wrong-length", "optimize", ("cost.u_lower", "5"), config=setkey("cost.u_lower", [0.0, 0.0])),
    C("cost-target-wrong-length", "optimize", ("cost.target", "10"), config=setkey("cost.target", [150.0, 150.0])),
    C("cost-hold-start-beyond-horizon", "optimize", ("cost.hold_start",), config=setkey("cost.hold_start", 100.0)),
    C("optimize-knot-spacing-ge-steps", "optimize", ("optimize.knot_spacing", "16"), config=setkey("optimize.knot_spacing", 16)),
    C("optimize-initial-control-wrong-length", "optimize", ("optimize.initial_control", "5"),
      config=setkey("optimize.initial_control", [1.0, 2.0])),
    # refused before any impulse experiment: no heat1d step, fast, rom.h5 untouched
    C("identify-order-above-hankel", "identify", ("identify.order", "15"), config=setkey("identify.order", 16),
      max_seconds=5.0),
    C("evaluate-oracle-too-many-states", "evaluate", ("evaluate.oracle_max_states", "oracle"),
      config=setkey("evaluate.oracle_max_states", 5)),
    # ... and under `soc run` with stale upstream artifacts: refused before optimize reruns.
    C("run-stale-nominal-identify-order-above-hankel", "run", ("identify.order",),
      config=edits(setkey("optimize.seed", 5), setkey("identify.order", 16)), max_seconds=5.0),
    C("run-stale-nominal-design-control-weight-0", "run", ("design.control_weight",),
      config=edits(setkey("optimize.seed", 5), setkey("design.control_weight", 0.0))),
    C("run-measurement-cov-0", "run", ("noise.measurement_cov",), config=setkey("noise.measurement_cov", 0.0)),
    C("run-stale-nominal-oracle-too-many-states", "run", ("evaluate.oracle_max_states",),
      config=edits(setkey("optimize.seed", 5), setkey("evaluate.oracle_max_states", 5))),
    C("run-fresh-upstream-design-control-weight-0", "run", ("design.control_weight",),
      config=setkey("design.control_weight", 0.0)),
    # --- the command line ----------------------------------------------------------------------
    C("cli-seed-negative", "optimize", ("--seed", "-1"), extra=("--seed", "-1")),
    C("cli-seed-not-int", "optimize", ("--seed", "abc"), extra=("--seed", "abc")),
    C("cli-evaluate-seed-negative", "evaluate", ("--seed",), extra=("--seed", "-2")),
    C("cli-runs-0", "evaluate", ("--runs", "0"), extra=("--runs", "0")),
    C("cli-runs-not-int", "evaluate", ("--runs", "x"), extra=("--runs", "x")),
    C("cli-unknown-option", "identify", ("--frobnicate",), extra=("--frobnicate",)),
    C("cli-unknown-command", "run", ("optimise",), argv=lambda cfg, run, tmp: ["optimise", "--config", cfg]),
    C("cli-missing-config", "design", ("--config",), argv=lambda cfg, run, tmp: ["design", "--run-dir", run]),
    C("cli-run-dir-is-file", "optimize", ("--run-dir", "not a directory"),
      argv=lambda cfg, run, tmp: ["optimize", "--config", cfg, "--run-dir", run / "nominal.h5", "--quiet"]),
    C("cli-run-dir-under-file", "evaluate", ("--run-dir", "sub"),
      argv=lambda cfg, run, tmp: ["evaluate", "--config", cfg, "--run-dir", run / "summary.json" / "sub", "--quiet"]),
    C("cli-run-dir-not-writable", "optimize", ("--run-dir", "writable"),
      read_only_run_dir=True),
    C("cli-inspect-no-argument", "inspect", ("ARTIFACT",), argv=lambda cfg, run, tmp: ["inspect"]),
    # --- artifacts: identify (reads nominal.h5) ------------------------------------------------
    C("identify-nominal-missing", "identify", ("nominal.h5", "soc optimize"), damage=rm("nominal.h5")),
    C("identify-nominal-truncated", "identify", ("nominal.h5", "soc optimize"), damage=truncate("nominal.h5")),
    C("identify-nominal-text", "identify", ("nominal.h5", "HDF5"), damage=text("nominal.h5")),
    C("identify-nominal-is-gains", "identify", ("nominal.h5", "soc/gains/1"), damage=copy_over("gains.h5", "nominal.h5")),
    C("identify-nominal-schema-2", "identify", ("nominal.h5", "soc/nominal/2"),
      damage=set_attr("nominal.h5", "schema", "soc/nominal/2")),
    C("identify-nominal-no-u", "identify", ("nominal.h5", "'u'"), damage=del_dataset("nominal.h5", "u")),
    C("identify-nominal-is-directory", "identify", ("nominal.h5",),
      damage=lambda run, tmp: ((run / "nominal.h5").unlink(), (run / "nominal.h5").mkdir())),
    C("identify-nominal-stale-config", "identify", ("nominal.h5", "soc optimize", "optimize"),
      config=setkey("optimize.ensemble_size", 7)),
    C("identify-nominal-stale-horizon", "identify", ("nominal.h5", "soc optimize", "horizon"),
      config=setkey("horizon.steps", 20)),
    C("identify-nominal-u-wrong-shape", "identify", ("nominal.h5", "'u'", "(15, 5)"),
      damage=replace_dataset("nominal.h5", "u", lambda a: a[:-1])),
    C("identify-nominal-u-strings", "identify", ("nominal.h5", "u"),
      damage=replace_dataset("nominal.h5", "u", lambda a: np.full(a.shape, b"abc")), no_model_steps=False),
    C("identify-nominal-u-nan", "identify", ("nominal.h5", "u"),
      damage=replace_dataset("nominal.h5", "u", lambda a: a * float("nan")), no_model_steps=False),
    C("identify-nominal-no-provenance", "identify", ("nominal.h5", "config_yaml"), damage=del_attr("nominal.h5", "config_yaml")),
    # --- artifacts: design (reads rom.h5) --------------------------------------------------------
    C("design-rom-missing", "design", ("rom.h5", "soc identify"), damage=rm("rom.h5")),
    C("design-rom-truncated", "design", ("rom.h5", "soc identify"), damage=truncate("rom.h5")),
    C("design-rom-text", "design", ("rom.h5", "HDF5"), damage=text("rom.h5")),
    C("design-rom-is-nominal", "design", ("rom.h5", "soc/nominal/1"), damage=copy_over("nominal.h5", "rom.h5")),
    C("design-rom-schema-2", "design", ("rom.h5", "soc/rom/2"), damage=set_attr("rom.h5", "schema", "soc/rom/2")),
    C("design-rom-no-A", "design", ("rom.h5", "'A'"), damage=del_dataset("rom.h5", "A")),
    C("design-rom-stale-config", "design", ("rom.h5", "soc identify", "identify"), config=setkey("identify.p", 4)),
    C("design-rom-stale-upstream", "design", ("rom.h5", "stale", "nominal.h5", "soc identify"),
      damage=rerun("optimize", "--seed", "3")),
    C("design-rom-wrong-dims", "design", ("rom.h5", "'B'", "time,rom,input"), damage=set_dims("rom.h5", "B", "time,input")),
    C("design-rom-A-wrong-shape", "design", ("rom.h5", "A"),
      damage=replace_dataset("rom.h5", "A", lambda a: a[:, :3, :3])),
    C("design-rom-A-nan", "design", ("rom.h5", "A"),
      damage=replace_dataset("rom.h5", "A", lambda a: a * float("nan"))),
    C("design-rom-no-config-sha", "design", ("rom.h5", "config_sha256"), damage=del_attr("rom.h5", "config_sha256")),
    # --- artifacts: evaluate (reads nominal.h5, rom.h5, gains.h5) ---------------------------------
    C("evaluate-gains-missing", "evaluate", ("gains.h5", "soc design"), damage=rm("gains.h5")),
    C("evaluate-gains-truncated", "evaluate", ("gains.h5", "soc design"), damage=truncate("gains.h5")),
    C("evaluate-gains-text", "evaluate", ("gains.h5", "HDF5"), damage=text("gains.h5")),
    C("evaluate-gains-is-rom", "evaluate", ("gains.h5", "soc/rom/1"), damage=copy_over("rom.h5", "gains.h5")),
    C("evaluate-gains-schema-2", "evaluate", ("gains.h5", "soc/gains/2"), damage=set_attr("gains.h5", "schema", "soc/gains/2")),
    C("evaluate-gains-no-K", "evaluate", ("gains.h5", "'K'"), damage=del_dataset("gains.h5", "K")),
    C("evaluate-nominal-missing", "evaluate", ("nominal.h5", "soc optimize"), damage=rm("nominal.h5")),
    C("evaluate-rom-no-C", "evaluate", ("rom.h5", "'C'"), damage=del_dataset("rom.h5", "C")),
    C("evaluate-nominal-stale-config", "evaluate", ("nominal.h5", "soc optimize", "cost"),
      config=setkey("cost.hold_weight", 5.0)),   # not cost.band: only evaluate reads it (facts.SCORING_ONLY)
    C("evaluate-gains-stale-config", "evaluate", ("gains.h5", "soc design", "design"),
      config=setkey("design.output_weight", 2.0)),
    C("evaluate-gains-stale-upstream", "evaluate", ("gains.h5", "stale", "rom.h5", "soc design"),
      damage=rerun("identify")),
    C("evaluate-gains-L-wrong-shape", "evaluate", ("gains.h5", "L"),
      damage=replace_dataset("gains.h5", "L", lambda a: a[:, :2, :])),
    C("evaluate-gains-K-nan", "evaluate", ("gains.h5", "K"), no_model_steps=False,
      damage=replace_dataset("gains.h5", "K", lambda a: a * float("nan"))),
    C("evaluate-nominal-bad-provenance", "evaluate", ("nominal.h5", "upstream_sha256"),
      damage=set_attr("nominal.h5", "upstream_sha256", "{not json")),
    # --- inspect -----------------------------------------------------------------------------------
    C("inspect-missing", "inspect", ("nope.h5", "not found"), argv=lambda cfg, run, tmp: ["inspect", run / "nope.h5"]),
    C("inspect-text", "inspect", ("notes.h5", "HDF5"), damage=lambda run, tmp: (run / "notes.h5").write_text("hello\n"),
      argv=lambda cfg, run, tmp: ["inspect", run / "notes.h5"]),
    C("inspect-foreign-schema", "inspect", ("other.h5", "someone/else/1"), damage=foreign_h5("other.h5"),
      argv=lambda cfg, run, tmp: ["inspect", run / "other.h5"]),
    C("inspect-truncated", "inspect", ("rom.h5",), damage=truncate("rom.h5"),
      argv=lambda cfg, run, tmp: ["inspect", run / "rom.h5"]),
    C("inspect-schema-2", "inspect", ("nominal.h5", "soc/nominal/2"), damage=set_attr("nominal.h5", "schema", "soc/nominal/2"),
      argv=lambda cfg, run, tmp: ["inspect", run / "nominal.h5"]),
    C("inspect-dataset-missing", "inspect", ("gains.h5", "'L'"), damage=del_dataset("gains.h5", "L"),
      argv=lambda cfg, run, tmp: ["inspect", run / "gains.h5"]),
    C("inspect-directory", "inspect", ("run",), argv=lambda cfg, run, tmp: ["inspect", run]),
    # --- misbehaving models (plugins of tests/plugins/linear.py) ------------------------------------
    C("plugin-step-wrong-shape", "optimize", ("step(", "returned shape"), config=plugin("wrong_shape")),
    C("plugin-observe-wrong-shape", "optimize", ("observe(", "returned shape"), config=plugin("wrong_observe")),
    C("plugin-step-nan-at-k3", "optimize", ("non-finite", "k=3"), config=plugin("diverges")),
    C("plugin-step-inf-at-k5", "run", ("non-finite", "k=5"), config=plugin("nonfinite_at_k5")),
    C("plugin-observe-nan", "optimize", ("observe(", "non-finite", "k="), config=plugin("observe_nan")),
    C("plugin-step-raises", "optimize", ("RuntimeError", "solver blew up"), config=plugin("raises")),
    C("plugin-step-raises-at-k4", "optimize", ("k=4", "negative density in cell 3"), config=plugin("raises_at_k4")),
    C("plugin-initial-state-wrong-shape", "optimize", ("initial_state()", "shape"), config=plugin("wrong_initial_state")),
    C("plugin-step-object-dtype", "optimize", ("dtype", "object"), config=plugin("object_dtype")),
    C("plugin-step-complex-dtype", "optimize", ("dtype", "complex"), config=plugin("complex_dtype")),
    C("plugin-step-returns-list", "optimize", ("step(", "list"), config=plugin("returns_list")),
    C("plugin-n-x-0", "optimize", ("n_x", "0"), config=plugin("no_states")),
    C("plugin-dt-negative", "optimize", ("dt",), config=plugin("bad_dt")),
    C("plugin-no-observe", "optimize", ("observe",), config=plugin("no_observe")),
]


def _params():
    for case in CASES:
        marks = [pytest.mark.xfail(reason=case.xfail, strict=True)] if case.xfail else []
        yield pytest.param(case, id=case.id, marks=marks)


@pytest.mark.parametrize("case", list(_params()))
def test_bad_input(case: Case, base_run: Path, tmp_path: Path, monkeypatch):
    run = tmp_path / "run"
    shutil.copytree(base_run, run)
    cfg = tmp_path / "cfg.yaml"
    if isinstance(case.raw_config, bytes):
        cfg.write_bytes(case.raw_config)
    elif case.raw_config is not None:
        cfg.write_text(case.raw_config)
    else:
        data = copy.deepcopy(TINY)
        if case.config is not None:
            case.config(data)
        write_yaml(cfg, data)
    if case.damage is not None:
        case.damage(run, tmp_path)
    if case.read_only_run_dir:
        run.chmod(0o500)
        if os.access(run, os.W_OK):
            run.chmod(0o755)
            pytest.skip("permissions are not enforced for this user (root): the directory stays writable")
    before = snapshot(run)
    assert before, "the run directory should hold artifacts"

    steps = []
    original = Heat1D.step

    def counting(self, x, u, k):
        steps.append(x.shape[0])
        return original(self, x, u, k)

    monkeypatch.setattr(Heat1D, "step", counting)

    if case.argv is not None:
        argv = case.argv(cfg, run, tmp_path)
    else:
        argv = [case.command, "--config", cfg, "--run-dir", run, "--quiet", *case.extra]
    t0 = time.perf_counter()
    try:
        result = invoke(argv)
    finally:
        if case.read_only_run_dir:
            run.chmod(0o755)
    seconds = time.perf_counter() - t0

    err = stderr_of(result)
    lines = [line for line in err.splitlines() if line.strip()]
    context = f"exit {result.exit_code}\n--- output:\n{result.output}"
    assert result.exit_code == 2, context
    assert "Traceback" not in result.output, context
    assert 1 <= len(lines) <= 2, context
    for fragment in case.fragments:
        assert fragment in err, f"{fragment!r} not on stderr\n{context}"
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        raise AssertionError(f"an exception escaped: {result.exception!r}")

    after = snapshot(run)
    for name, (sha, mtime) in before.items():
        assert name in after, f"{name} was removed\n{context}"
        assert after[name][0] == sha, f"{name} was modified\n{context}"
        assert after[name][1] == mtime, f"{name} was touched (mtime)\n{context}"
    leftovers = [name for name in after if ".tmp." in name]
    assert not leftovers, f"temporaries left: {leftovers}"
    if case.no_model_steps:
        assert not steps, f"heat1d was stepped {len(steps)} times ({sum(steps)} state-steps) before the error\n{context}"
    assert seconds < case.max_seconds, f"took {seconds:.1f} s"


def test_case_ids_are_unique():
    ids = [c.id for c in CASES]
    assert len(ids) == len(set(ids))
    assert len(ids) >= 60


def test_debug_shows_traceback_and_still_exits_2(base_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(base_run, run)
    (run / "nominal.h5").unlink()
    before = snapshot(run)
    cfg = write_yaml(tmp_path / "cfg.yaml", TINY)
    result = invoke(["identify", "--config", cfg, "--run-dir", run, "--quiet", "--debug"])
    assert result.exit_code == 2, result.output
    err = stderr_of(result)
    assert "Traceback" in err
    assert "ArtifactError" in err
    assert "nominal.h5" in err.strip().splitlines()[-1]
    assert snapshot(run) == before


def test_debug_config_error_traceback(tmp_path):
    cfg = write_yaml(tmp_path / "cfg.yaml", {**TINY, "identify": {"p": -3}})
    result = invoke(["optimize", "--config", cfg, "--run-dir", tmp_path / "run", "--quiet", "--debug"])
    assert result.exit_code == 2, result.output
    err = stderr_of(result)
    assert "Traceback" in err and "ConfigError" in err
    assert "identify.p" in err.strip().splitlines()[-1]


def test_progress_does_not_hide_the_error(base_run, tmp_path):
    """Without --quiet a refused config still prints only the error (no progress before it)."""
    run = tmp_path / "run"
    shutil.copytree(base_run, run)
    cfg = write_yaml(tmp_path / "cfg.yaml", {**TINY, "design": {"control_weight": 0.0}})
    result = invoke(["design", "--config", cfg, "--run-dir", run])
    assert result.exit_code == 2, result.output
    lines = [line for line in stderr_of(result).splitlines() if line.strip()]
    assert len(lines) == 1 and "design.control_weight" in lines[0], result.output


@pytest.mark.parametrize("value", ["two", "0"])
def test_a_bad_model_thread_count_is_one_line_before_any_work(tmp_path, monkeypatch, value):
    from soc_cli.numerics import threads

    monkeypatch.setenv("SOC_MODEL_THREADS", value)
    monkeypatch.setattr(threads, "_count", None)     # read again from the environment
    config = write_yaml(tmp_path / "c.yaml", TINY)
    result = clirun.invoke("run", "--config", config, "--run-dir", tmp_path / "run", "--quiet")
    assert result.exit_code == 2, result.output
    err = stderr_of(result).strip()
    assert err.count("\n") == 0 and f"SOC_MODEL_THREADS={value!r}" in err and "positive integer" in err, err
    assert not (tmp_path / "run").exists()
