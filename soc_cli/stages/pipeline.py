"""``soc run``: the stages in order, skipping those whose artifact is fresh.

Each stage module (named after its entry in :data:`soc_cli.facts.STAGES`) offers
``check(cfg, problem)`` — its settings checks that need no artifact — and
``run(cfg, run_dir, progress, force, problem, executor)``. ``soc run`` opens one executor for all
the stages it runs (:func:`~.common.stage_executor`), so a pool or a LocalCluster starts once,
when the first stage needs it, and its workers keep their rebuilt models between stages.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

from ..artifacts import read_header
from ..config import Config
from ..errors import ArtifactError, ConfigError
from ..facts import STAGE, STAGES
from ..progress import QUIET, Progress
from . import chance
from .common import (StageResult, check_chain, overrides_text, prepare, provenance_staleness, run_directory,
                     set_staleness, stage_executor, staleness)
from .model_code import model_code
from .problem import Problem

__all__ = ["run_pipeline", "preflight", "stage_module", "freshness", "PipelineStep"]


def stage_module(name: str) -> ModuleType:
    """The module of stage ``name`` (``soc_cli.stages.<name>``)."""
    return importlib.import_module(f"{__package__}.{name}")


def preflight(cfg: Config) -> Problem:
    """Every check of every stage that needs no artifact, before any work starts.

    A typo in the evaluate section must not cost a user the optimize stage's hours.
    """
    return prepare(cfg, [stage_module(s.name).check for s in STAGES] + [chance.check])


def freshness(cfg: Config, run_dir: Path, name: str, code: dict[str, str] | None = None) -> tuple[bool, str]:
    """Whether stage ``name``'s artifact is fresh, and why not (or, if fresh, how it was made).

    ``code``: the model's code (:func:`~.model_code.model_code`; None: taken from ``cfg``)."""
    facts = STAGE[name]
    path = run_dir / facts.filename
    if not path.exists():
        return False, "not made yet"
    try:
        header = read_header(path, facts.kind)
    except ArtifactError as err:
        return False, str(err)
    if code is None:
        code = model_code(cfg.model.model_dump(), cfg.base_dir)
    why = staleness(cfg, run_dir, header) or provenance_staleness(run_dir, header, code) or set_staleness(run_dir, name)
    if why is not None:
        return False, why
    if header.overrides:
        return True, (f"made with the command-line override {overrides_text(header.overrides)}; "
                      f"`soc run --from {name}` remakes it from the config")
    return True, ""


@dataclass(frozen=True)
class PipelineStep:
    """What ``soc run`` did with one stage: ran it (``result``) or kept its artifact (``note``)."""

    name: str
    result: StageResult | None
    note: str = ""

    @property
    def summary(self) -> str:
        if self.result is not None:
            return self.result.summary
        return f"{self.name}: fresh, skipped" + (f" ({self.note})" if self.note else "")


def run_pipeline(cfg: Config, run_dir: str | Path, progress: Progress = QUIET, force: bool = False,
                 start: str | None = None) -> list[PipelineStep]:
    """Run every stage whose artifact is missing or stale, and every stage after it.

    Parameters
    ----------
    force : rerun every stage (from ``start`` on), fresh or not; with ``start``, go on even
        when a stage before it is stale (with a warning)
    start : a stage name: rerun it and the stages after it; the stages before it are kept
        (and must be fresh, unless ``force``)
    """
    if start is not None and start not in STAGE:
        raise ConfigError(f"--from {start}: unknown stage; expected one of: {', '.join(STAGE)}")
    problem = preflight(cfg)
    first = [s.name for s in STAGES].index(start) if start is not None else 0
    steps: list[PipelineStep] = []
    code = model_code(problem.model.spec, problem.model.base_dir)
    with run_directory(run_dir, create=True, progress=progress) as run_dir, stage_executor(cfg, problem) as executor:
        if first:
            # The stages before --from are kept as they are: the first one run checks them.
            check_chain(cfg, run_dir, start, force, progress, code=code)
            steps += [PipelineStep(s.name, None, "kept: before --from") for s in STAGES[:first]]
        rerun = force or start is not None
        for facts in STAGES[first:]:
            if cfg.cost.band_probability is not None and facts.name in chance.PLANNING and first == 0:
                # the rounds: optimize, identify and design together (stages/chance.py); a --from
                # past optimize keeps the nominal and reruns the stages after it as they are
                if facts.name != chance.PLANNING[0]:
                    continue
                if not rerun and all(freshness(cfg, run_dir, n)[0] for n in chance.PLANNING) \
                        and chance.planned(run_dir):
                    steps += [PipelineStep(n, None, "planned in rounds for cost.band_probability")
                              for n in chance.PLANNING]
                    continue
                rerun = True
                results, text = chance.run_rounds(cfg, run_dir, progress, force, problem, executor, stage_module)
                steps += [PipelineStep(chance.PLANNING[i % len(chance.PLANNING)], r) for i, r in enumerate(results)]
                steps.append(PipelineStep("rounds", StageResult(run_dir, text, 0.0)))
                continue
            if not rerun:
                fresh, note = freshness(cfg, run_dir, facts.name, code)
                if fresh:
                    steps.append(PipelineStep(facts.name, None, note))
                    continue
                rerun = True
            result = stage_module(facts.name).run(cfg, run_dir, progress=progress, force=force, problem=problem,
                                                  executor=executor)
            steps.append(PipelineStep(facts.name, result))
    return steps
