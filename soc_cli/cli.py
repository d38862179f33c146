"""The ``soc`` command line: parse, call one stage function, map errors to exit codes.

Exit codes: 0 success; 2 bad input (config, argument, artifact, model), one line on stderr;
1 an internal failure (a bug) — the traceback with ``--debug``.
"""

from __future__ import annotations

import sys
import traceback
from functools import wraps
from pathlib import Path
from typing import Any, Callable

import click

from ._version import __version__
from .config import Config, load_config
from .errors import ArtifactError, SocError
from .facts import STAGES
from .lifetime import Terminated, exit_code, mark_tree, signals_as_interrupts
from .progress import Progress

__all__ = ["cli", "main"]


class _Group(click.Group):
    """A click group whose usage errors are one line on stderr (exit 2), like our own errors."""

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        try:
            rv = super().main(args=args, prog_name=prog_name or "soc", complete_var=complete_var,
                              standalone_mode=False, **extra)
        except click.exceptions.Exit as exc:
            sys.exit(exc.exit_code)
        except click.UsageError as exc:
            where = exc.ctx.command_path if exc.ctx is not None else "soc"
            click.echo(f"{where}: error: {exc.format_message()} (see '{where} --help')", err=True)
            sys.exit(2)
        except click.ClickException as exc:
            click.echo(f"soc: error: {exc.format_message()}", err=True)
            sys.exit(2)
        except click.Abort:
            click.echo("soc: aborted", err=True)
            sys.exit(130)
        sys.exit(rv if isinstance(rv, int) else 0)


def _guard(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Turn SocError into exit 2 and anything else into exit 1 (traceback with --debug); Ctrl-C,
    SIGTERM and SIGHUP into 130, 143 and 129, after the same cleanup (soc_cli/lifetime.py)."""

    @wraps(fn)
    def wrapper(*args: Any, debug: bool = False, **kwargs: Any) -> int:
        try:
            with signals_as_interrupts():
                fn(*args, **kwargs)
        except SocError as err:
            if debug:
                traceback.print_exc()
            where = click.get_current_context().command_path
            click.echo(f"{where}: error: {err}", err=True)
            return 2
        except KeyboardInterrupt as interrupt:     # Ctrl-C, or SIGTERM / SIGHUP (Terminated)
            click.echo(f"soc: stopped by {interrupt}" if isinstance(interrupt, Terminated) else "soc: interrupted",
                       err=True)
            return exit_code(interrupt)
        except Exception as err:  # a bug: say so, keep the traceback for --debug
            if debug:
                traceback.print_exc()
            click.echo(f"soc: internal error: {type(err).__name__}: {err} (rerun with --debug for the traceback)", err=True)
            return 1
        return 0

    return click.option("--debug", is_flag=True, help="Show tracebacks.")(wrapper)


_config_option = click.option(
    "--config", "config_path", required=True, type=click.Path(dir_okay=False, path_type=Path),
    help="Experiment config (YAML).",
)
_run_dir_option = click.option(
    "--run-dir", type=click.Path(path_type=Path), default=None,
    help="Where artifacts go [default: runs/<config file stem>/].",
)
_quiet_option = click.option("--quiet", is_flag=True, help="No progress output on stderr.")
_wait_option = click.option(
    "--wait", is_flag=True,
    help="If another soc is writing to the run directory, wait for it (else exit 2 at once, naming it).",
)
_force_option = click.option(
    "--force", is_flag=True,
    help="Go on even when an upstream artifact is stale (a warning says which; the artifact records it).",
)


def _load(config_path: Path, run_dir: Path | None, **overrides: Any) -> tuple[Config, Path]:
    cfg = load_config(config_path)
    given = {k: v for k, v in overrides.items() if v is not None}   # an option not given is None
    if given:
        cfg = cfg.with_overrides(given)
    return cfg, run_dir if run_dir is not None else Path("runs") / config_path.stem


def _progress(quiet: bool) -> Progress:
    return Progress(enabled=not quiet)


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="soc")
def cli() -> None:
    """Data-based stochastic control of large, partially observed systems.

    The separation-based pipeline: optimize -> identify -> design -> evaluate, each stage
    reading the config and the artifacts upstream of it in the run directory.
    """


def _stage(name: str, config_path: Path, run_dir: Path | None, quiet: bool, force: bool, wait: bool,
           extra: dict[str, Any] | None = None, **overrides: Any) -> None:
    """Load the config, run one stage, print its summary."""
    from .rundir import waiting
    from .stages.pipeline import stage_module

    extra = extra or {}     # keyword arguments of the stage's run beside the config's (identify's data)

    cfg, run_dir = _load(config_path, run_dir, **overrides)
    with waiting(wait):
        click.echo(stage_module(name).run(cfg, run_dir, progress=_progress(quiet), force=force, **extra).summary)


@cli.command()
@_config_option
@_run_dir_option
@click.option("--seed", type=click.IntRange(min=0), default=None,
              help="Override optimize.seed (recorded in nominal.h5; later stages accept it).")
@_quiet_option
@_force_option
@_wait_option
@_guard
def optimize(config_path: Path, run_dir: Path | None, seed: int | None, quiet: bool, force: bool, wait: bool) -> None:
    """Open-loop trajectory optimization in belief space -> nominal.h5."""
    _stage("optimize", config_path, run_dir, quiet, force, wait, **{"optimize.seed": seed})


@cli.command()
@_config_option
@_run_dir_option
@click.option("--data", "data", type=click.Path(path_type=Path), default=None,
              help="Identify from recorded deviations (NPZ or HDF5: du (M, T, n_u), dy (M, T+1, n_y)) "
                   "instead of experiments on the model; its sha256 is recorded in rom.h5.")
@_quiet_option
@_force_option
@_wait_option
@_guard
def identify(config_path: Path, run_dir: Path | None, data: Path | None, quiet: bool, force: bool,
             wait: bool) -> None:
    """Impulse experiments and time-varying ERA -> rom.h5."""
    _stage("identify", config_path, run_dir, quiet, force, wait, extra={} if data is None else {"data": data})


@cli.command()
@_config_option
@_run_dir_option
@_quiet_option
@_force_option
@_wait_option
@_guard
def design(config_path: Path, run_dir: Path | None, quiet: bool, force: bool, wait: bool) -> None:
    """Time-varying LQR and Kalman gains on the ROM -> gains.h5."""
    _stage("design", config_path, run_dir, quiet, force, wait)


@cli.command()
@_config_option
@_run_dir_option
@click.option("--runs", type=click.IntRange(min=1), default=None, help="Override evaluate.runs.")
@click.option("--seed", type=click.IntRange(min=0), default=None, help="Override evaluate.seed.")
@_quiet_option
@_force_option
@_wait_option
@_guard
def evaluate(config_path: Path, run_dir: Path | None, runs: int | None, seed: int | None, quiet: bool,
             force: bool, wait: bool) -> None:
    """Monte Carlo closed-loop runs on the true simulator -> evaluation.h5, summary.json, report.md."""
    _stage("evaluate", config_path, run_dir, quiet, force, wait, **{"evaluate.runs": runs, "evaluate.seed": seed})


@cli.command()
@_config_option
@_run_dir_option
@_quiet_option
@click.option("--force", is_flag=True, help="Rerun every stage (from --from on), fresh or not.")
@click.option("--from", "start", type=click.Choice([s.name for s in STAGES]), default=None,
              help="Rerun this stage and those after it (the ones before must be fresh, unless --force).")
@_wait_option
@_guard
def run(config_path: Path, run_dir: Path | None, quiet: bool, force: bool, start: str | None, wait: bool) -> None:
    """Run every stage in order, skipping those whose artifact is fresh."""
    from .rundir import waiting
    from .stages.pipeline import run_pipeline

    cfg, run_dir = _load(config_path, run_dir)
    with waiting(wait):
        steps = run_pipeline(cfg, run_dir, progress=_progress(quiet), force=force, start=start)
    for step in steps:
        click.echo(step.summary)


@cli.command()
@click.argument("artifact", type=click.Path(path_type=Path))
@click.option("--config-yaml/--no-config-yaml", default=True, help="Show the resolved config stored in it.")
@_guard
def inspect(artifact: Path, config_yaml: bool) -> None:
    """Human-readable summary of any artifact."""
    from .report.inspect import describe

    click.echo(describe(artifact, show_config=config_yaml))


@cli.command()
@click.argument("run_dir", type=click.Path(path_type=Path))
@_wait_option
@_guard
def report(run_dir: Path, wait: bool) -> None:
    """Redraw figures/ and report.md of a run directory from its artifacts."""
    from .report.render import render_report
    from .rundir import waiting

    if not run_dir.is_dir():
        raise ArtifactError(f"{run_dir}: not a run directory")
    with waiting(wait):
        paths = render_report(run_dir)
    click.echo(f"report: {len(paths) - 1} figures and {paths[-1]}")


def main() -> None:
    mark_tree()
    cli(prog_name="soc")


if __name__ == "__main__":
    main()
