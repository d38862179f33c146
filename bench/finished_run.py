"""A finished ``soc run`` read back for the paired studies in bench/ (region_task, rate_task,
replan_task): the config, the model and problem it states, and the typed nominal, ROM and gains
of its run directory, with the Monte Carlo plan of its evaluate section."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

from soc_cli import build_model, load_config
from soc_cli.artifacts import read_artifact
from soc_cli.numerics.linear import ROM, Gains, Nominal
from soc_cli.numerics.simulation.montecarlo import RunPlan
from soc_cli.stages.evaluate import saturation_bounds
from soc_cli.stages.linear import gains_from, nominal_from, rom_from
from soc_cli.stages.problem import Problem, build_problem


@dataclass
class FinishedRun:
    cfg: object
    model: object
    problem: Problem
    nominal: Nominal
    rom: ROM
    gains: Gains
    plan: RunPlan


def arguments(doc: str, config: str | None, runs: int | None) -> argparse.Namespace:
    """``RUN_DIR [--config C] [--runs R]``; ``config`` None makes ``--config`` required."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("run_dir")
    ap.add_argument("--config", default=config, required=config is None)
    ap.add_argument("--runs", type=int, default=runs)
    return ap.parse_args()


def read_run(args: argparse.Namespace) -> FinishedRun:
    """The run directory ``args.run_dir`` of ``args.config``, its runs ``args.runs`` or the config's."""
    cfg = load_config(args.config)
    model = build_model(cfg.model, base_dir=cfg.base_dir)
    problem = build_problem(cfg, model)
    run = Path(args.run_dir)
    nominal = nominal_from(read_artifact(run / "nominal.h5", "nominal"), problem, states=True)
    rom = rom_from(read_artifact(run / "rom.h5", "rom"), problem)
    gains = gains_from(read_artifact(run / "gains.h5", "gains"), rom)
    plan = RunPlan(args.runs or cfg.evaluate.runs, cfg.evaluate.seed, 500, saturation_bounds(cfg, problem))
    return FinishedRun(cfg, model, problem, nominal, rom, gains, plan)
