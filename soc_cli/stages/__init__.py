"""Stages: bind config and artifacts to the numerics (check -> load -> compute -> write).

One function per stage, each taking a config and a run directory::

    run_optimize(cfg, run_dir)   -> nominal.h5
    run_identify(cfg, run_dir)   -> rom.h5
    run_design(cfg, run_dir)     -> gains.h5
    run_evaluate(cfg, run_dir)   -> evaluation.h5, summary.json, report.md, figures/
    run_pipeline(cfg, run_dir)   -> the stages in order, skipping fresh ones

(each stage module's ``run``, the one function :mod:`.pipeline` and the CLI call by the stage's
name). Each takes ``progress=Progress()`` (stderr output; default silent) and ``force=False`` (go on
past a stale upstream artifact, with a warning) and returns a :class:`StageResult`.
"""

from .common import StageResult
from .design import run as run_design
from .evaluate import run as run_evaluate
from .identify import run as run_identify
from .optimize import run as run_optimize
from .pipeline import PipelineStep, run_pipeline
from .problem import Problem, build_problem

__all__ = ["run_optimize", "run_identify", "run_design", "run_evaluate", "run_pipeline", "StageResult",
           "PipelineStep", "Problem", "build_problem"]
