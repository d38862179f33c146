"""``soc run``: the stages in order, skipping those whose artifact is fresh."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from ..artifacts import FILENAMES, read_artifact
from ..config import Config
from ..errors import ArtifactError
from ..progress import QUIET, Progress
from .common import StageResult, check_fresh, prepare_run_dir
from .design import run_design
from .evaluate import run_evaluate
from .identify import run_identify
from .optimize import run_optimize

__all__ = ["STAGES", "run_pipeline", "is_fresh"]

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


def run_pipeline(cfg: Config, run_dir: str | Path, progress: Progress = QUIET) -> list[tuple[str, StageResult | None]]:
    """Run every stage whose artifact is missing or stale (and all below it)."""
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
