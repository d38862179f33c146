"""The command line run in-process for the tests: ``invoke``, its stderr, a YAML file written."""

from __future__ import annotations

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
