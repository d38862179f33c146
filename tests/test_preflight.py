"""The size preflight (soc_cli.stages.preflight): absurd sizes refused through the CLI before any
work, with one line naming the estimate and the key, every artifact left as it was; the
estimates against the measured peak of the arrays they model."""

import contextlib
import hashlib
import resource
import tracemalloc

import pytest
from threadpoolctl import threadpool_limits

from soc_cli import load_config
from soc_cli.models import build_model
from soc_cli.stages import pipeline
from soc_cli.stages.preflight import fmt_bytes, stage_needs, total_bytes
from tests.clirun import invoke, stderr_of, write_yaml
from tests.tiny import tiny_config


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished tiny run directory and its config."""
    root = tmp_path_factory.mktemp("preflight")
    cfg = write_yaml(root / "tiny.yaml", tiny_config())
    run_dir = root / "run"
    result = invoke("run", "--config", cfg, "--run-dir", run_dir, "--quiet")
    assert result.exit_code == 0, result.output
    return root, run_dir


def digests(run_dir):
    return {p.relative_to(run_dir): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(run_dir.rglob("*")) if p.is_file()}


@contextlib.contextmanager
def address_space_cap(extra=4 * 2**30):
    """Cap this process's address space a few GiB above its use, so a preflight that let an
    absurd size through fails fast with MemoryError instead of taking the machine's memory."""
    with open("/proc/self/statm") as f:
        used = int(f.read().split()[0]) * resource.getpagesize()
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    resource.setrlimit(resource.RLIMIT_AS, (used + extra, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


ABSURD = [
    ("evaluate", "runs", 10**12, "evaluate.runs"),
    ("optimize", "ensemble_size", 10**9, "optimize.ensemble_size"),
    ("horizon", "steps", 10**9, "horizon.steps"),
    ("identify", "p", 10**8, "identify.p"),
    ("evaluate", "runs", 10**30, "evaluate.runs"),          # beyond int64: no overflow anywhere
    ("horizon", "steps", 10**25, "horizon.steps"),
    ("evaluate", "batch_size", 10**12, "evaluate.batch_size"),
]


@pytest.mark.parametrize("section, key, value, named", ABSURD, ids=[f"{a}.{b}={c:.0e}" for a, b, c, _ in ABSURD])
def test_soc_run_refuses_an_absurd_size_before_any_work(finished, section, key, value, named):
    root, run_dir = finished
    before = digests(run_dir)
    data = tiny_config()
    data.setdefault(section, {})[key] = value
    cfg = write_yaml(root / f"{section}_{key}.yaml", data)
    with address_space_cap():
        result = invoke("run", "--config", cfg, "--run-dir", run_dir, "--quiet")
    err = stderr_of(result).strip()
    assert result.exit_code == 2, result.output
    assert len(err.splitlines()) == 1 and err.startswith("soc run: error: " + named), err
    assert "Traceback" not in result.output and "MemoryError" not in result.output
    if named != "evaluate.batch_size":   # batch_size keeps its own message (common.batch_limit)
        assert "GiB of memory" in err and "available on this machine" in err and f"lower {named}" in err
    assert digests(run_dir) == before


def test_a_single_stage_refuses_too(finished):
    root, run_dir = finished
    before = digests(run_dir)
    cfg = write_yaml(root / "runs.yaml", tiny_config(evaluate={"runs": 10**12}))
    result = invoke("evaluate", "--config", cfg, "--run-dir", run_dir, "--quiet")
    assert result.exit_code == 2 and "evaluate.runs" in stderr_of(result)
    assert digests(run_dir) == before


def test_the_oracle_limit_names_its_estimate_and_null_lifts_it(finished):
    root, run_dir = finished
    before = digests(run_dir)
    cfg = write_yaml(root / "oracle.yaml", tiny_config(evaluate={"oracle_max_states": 5}))
    result = invoke("run", "--config", cfg, "--run-dir", run_dir, "--quiet")
    err = stderr_of(result).strip()
    assert result.exit_code == 2 and len(err.splitlines()) == 1, err
    assert "evaluate.oracle_max_states" in err and "n_x = 10" in err and "would hold about" in err
    assert "model steps of linearization" in err and "null = no limit" in err
    assert digests(run_dir) == before
    assert load_config(write_yaml(root / "null.yaml", tiny_config(evaluate={"oracle_max_states": None}))) \
        .evaluate.oracle_max_states is None
    assert load_config(cfg).with_overrides({}).evaluate.oracle_max_states == 5


@pytest.mark.parametrize("stage, sections", [
    ("optimize", {"optimize": {"ensemble_size": 3000, "method": "lbfgsb", "max_iter": 1}}),
    ("identify", {"identify": {"p": 1500, "q": 3, "max_lag": None}}),
    ("evaluate", {"evaluate": {"runs": 20000, "controllers": ["closed_loop", "open_loop"], "figures": False}}),
])
def test_the_estimate_is_within_a_factor_two_of_the_measured_peak(tmp_path, stage, sections):
    """tracemalloc's peak of the stage (numpy's arrays included) against the estimate, on cases
    where the estimated terms dominate (a long Hankel window, an ensemble, many runs)."""
    cfg = load_config(write_yaml(tmp_path / "c.yaml", tiny_config(**sections)))
    run_dir = tmp_path / "run"
    names = [s.name for s in pipeline.STAGES]
    with threadpool_limits(1, user_api="blas"):
        for name in names[:names.index(stage)]:
            pipeline.stage_module(name).run(cfg, run_dir)
        model = build_model(cfg.model, base_dir=cfg.base_dir)
        estimate = total_bytes(stage_needs(cfg, model, stage))
        tracemalloc.start()
        try:
            pipeline.stage_module(stage).run(cfg, run_dir)
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
    assert peak > 10 * 2**20            # the modelled arrays dominate the stage's fixed costs
    assert 0.5 <= estimate / peak <= 2, (fmt_bytes(estimate), fmt_bytes(peak))


def test_byte_counts_read_as_short_numbers():
    assert fmt_bytes(35 * 2**20) == "35 MiB" and fmt_bytes(12 * 1024) == "12 KiB"
    assert fmt_bytes(int(1.25 * 2**30)) == "1.2 GiB"
    assert fmt_bytes(358 * 2**30) == "358 GiB"
    assert fmt_bytes(10**40) == "9.3e+30 GiB"
