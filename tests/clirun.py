"""The command line run in-process for the tests: ``invoke``, its stderr, a YAML file written, a
finished run directory and a private copy of it."""

from __future__ import annotations

import shutil
import signal
from pathlib import Path
from typing import Any

import yaml
from click.testing import CliRunner

from soc_cli.cli import cli


def invoke(*args: Any):
    """``soc ARGS...`` in this process (each argument through ``str``)."""
    return CliRunner().invoke(cli, [str(a) for a in args], prog_name="soc")


def stderr_of(result) -> str:
    """What the command wrote on stderr."""
    try:
        return result.stderr
    except (ValueError, AttributeError):  # click < 8.2 without a separate stderr
        return result.output


def write_yaml(path: Path, data: Any) -> Path:
    """``data`` as YAML at ``path`` (keys in their order); the path."""
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def finished_run(root: Path, config: dict) -> tuple[Path, Path]:
    """``soc run`` of ``config`` in ``root`` (quiet, must succeed): the config file and the run directory."""
    cfg = write_yaml(root / "tiny.yaml", config)
    run = root / "run"
    result = invoke("run", "--config", cfg, "--run-dir", run, "--quiet")
    assert result.exit_code == 0, result.output
    return cfg, run


def copy_of(finished: tuple[Path, Path], where: Path) -> tuple[Path, Path]:
    """A test's own copy of a finished run directory (the config is shared, read only)."""
    cfg, run = finished
    shutil.copytree(run, where / "run")
    return cfg, where / "run"


def interruptible() -> None:
    """``preexec_fn`` for a ``soc`` started to be sent SIGINT: the terminal's default action, even
    where the tests themselves run with SIGINT ignored (a shell's background job, ``nohup``),
    which the child would otherwise inherit and keep (Python installs its handler only over
    SIG_DFL)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
