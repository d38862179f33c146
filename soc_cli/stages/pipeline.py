"""``soc run``: the stages in order, skipping those whose artifact is fresh."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from ..artifacts import FILENAMES, read_artifact
from ..config import Config
from ..errors import ArtifactError
from ..progress import QUIET, Progress
from .common import StageResult, batch_limit, check_fresh, prepare_run_dir
from ..models import build_model
from .design import design_weights, run_design
from .evaluate import check_evaluate_settings, run_evaluate
from .identify import check_identify_settings, run_identify
from .optimize import belief_setup, check_optimize_settings, run_optimize

__all__ = ["STAGES", "run_pipeline", "is_fresh", "preflight"]

# (stage name, artifact kind, stage function), in pipeline order.
STAGES: list[tuple[str, str, Callable[..., StageResult]]] = [
    ("optimize", "nominal", run_optimize),
    ("identify", "rom", run_identify),
    ("design", "gains", run_design),
    ("evaluate", "evaluation", run_evaluate),
]


def is_fresh(cfg: Config, run_dir: Path, kind: str) -> bool:
    """Whether the artifact of ``kind`` exists, is valid and was made from this config and upstream."""
    path = run_dir / FILENAMES[kind]
    if not path.exists():
        return False
    try:
        check_fresh(read_artifact(path, kind), cfg, run_dir)
    except ArtifactError:
        return False
    return True


def preflight(cfg: Config) -> None:
    """Every check of every stage's settings that needs no artifact, before any work starts.

    A typo in the evaluate section must not cost a user the optimize stage's hours.
    """
    model = build_model(cfg.model)
    belief_setup(cfg, model)                              # cost, noise and initial covariance
    check_optimize_settings(cfg, model)
    check_identify_settings(cfg, model.n_u, model.n_y)
    design_weights(cfg, model.n_u, model.n_y)
    check_evaluate_settings(cfg, model)
    batch_limit(cfg.identify.batch_size, model.n_x, "identify.batch_size")


def run_pipeline(cfg: Config, run_dir: str | Path, progress: Progress = QUIET) -> list[tuple[str, StageResult | None]]:
    """Run every stage whose artifact is missing or stale (and all below it)."""
    preflight(cfg)
    run_dir = prepare_run_dir(run_dir)
    results: list[tuple[str, StageResult | None]] = []
    rerun = False
    for name, kind, fn in STAGES:
        if not rerun and is_fresh(cfg, run_dir, kind):
            results.append((name, None))
            continue
        rerun = True
        results.append((name, fn(cfg, run_dir, progress=progress)))
    return results
