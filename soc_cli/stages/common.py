"""What every stage shares: the order of its checks, run directories, the upstream chain,
provenance.

A stage runs in this order (:func:`run_stage`), so that each mistake is reported as itself:

1. the model is built and the config resolved against it (:func:`~.problem.build_problem`),
   and the stage's own settings are checked — no artifact is opened yet;
2. the run directory must exist (optimize creates it, and removes it again if it fails before
   writing anything into a directory it created);
3. every artifact upstream of the stage, transitively, is checked against the config and
   against the files it was made from (:func:`check_chain`); the first stale one is named with
   the command that refreshes it (``--force`` goes on with a warning instead);
4. the stage computes — its independent rollouts on the config's executor
   (:mod:`soc_cli.executors`), opened here and closed when the stage ends — and returns its
   outputs (:class:`StageOutput`: datasets, attributes and, for evaluate, the rest of its set);
   :func:`run_stage` writes them, with their provenance, as one set (:mod:`soc_cli.rundir`).

From step 2 on the stage holds the run directory's writer lock: no other soc writes there while
it checks, reads and publishes, and what dead writers left is repaired first.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
from threadpoolctl import threadpool_limits

from ..artifacts import (Artifact, Header, Provenance, SpillFile, artifact_nbytes, build_artifact,
                         build_artifact_file, file_sha256, newer_schema, read_artifact, read_header, verify_artifact)
from ..config import Config, section_hash
from ..errors import ArtifactError, ConfigError, NumericalError
from ..executors import Executor, blas_thread_count, check_executor, open_executor
from ..facts import BY_KIND, GUARDS, SCORING_ONLY, SECTION_FILES, STAGE, STAGES, StageFacts, ancestors
from ..models import CheckedModel, build_model, tridiag
from ..progress import QUIET, Progress
from ..numerics import buffers
from ..yamlio import load_yaml_text
from .preflight import check_problem
from ..rundir import MANIFEST, Publication, check_target, published, recover, writer_lock
from .model_code import code_staleness, model_code
from .problem import Problem, build_problem

__all__ = ["StageResult", "StageOutput", "StageContext", "run_stage", "provenance_staleness", "set_staleness", "check_chain", "staleness", "overrides_text", "expect_shapes",
           "batch_limit", "naming", "run_directory", "stage_executor"]

# Memory budget of one batched model call when a stage's batch_size is not set.
_BATCH_BYTES = 512 * 2**20


@dataclass(frozen=True)
class StageResult:
    """What a stage function returns.

    Attributes
    ----------
    path : Path of the artifact it wrote
    summary : str, the paragraph ``soc`` prints on stdout
    seconds : float, wall time of the stage
    """

    path: Path
    summary: str
    seconds: float


@dataclass(frozen=True)
class StageOutput:
    """What a stage's compute returns: its artifact's datasets and attributes (and for evaluate
    the rest of its set); :func:`run_stage` writes them with their provenance.

    Attributes
    ----------
    datasets : mapping name -> ``(array, dims)`` or name -> mapping (a group)
    attrs : the artifact's own root attributes
    summary : the paragraph ``soc`` prints on stdout
    seed : the seed recorded (None: the chain's)
    files : more members of the set, relative path -> bytes (evaluate: ``summary.json``)
    render : files drawn from the staged artifact (its path and its sha256) -> relative path -> bytes
        (evaluate: ``report.md`` and ``figures/*.png``), or None
    candidates : files an older version of the set may have had (removed when this one has not)
    """

    datasets: Any
    attrs: Any
    summary: str
    seed: int | None = None
    files: Any = field(default_factory=dict)
    render: Callable[[Path, str], Any] | None = None
    candidates: tuple[str, ...] = ()


def _memory_bytes() -> int | None:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def batch_limit(configured: int | None, n_x: int, key: str = "batch_size") -> int:
    """Rollouts per ``model.step`` call: the configured value, or what fits the budget.

    A configured value whose batch could not fit in this machine's memory is refused up front
    (``key`` names it), rather than failing hours later.
    """
    # A few state-sized temporaries per rollout (the model's own work and the stage's copies).
    per_rollout = 8 * n_x * 8
    if configured is None:
        return max(1, _BATCH_BYTES // per_rollout)
    memory = _memory_bytes()
    if memory is not None and configured * per_rollout > memory:
        raise ConfigError(
            f"{key}: {configured} rollouts of {n_x} states need about {configured * per_rollout / 2**30:.0f} GiB, "
            f"more than this machine's {memory / 2**30:.0f} GiB; lower it or leave it null (automatic)"
        )
    return int(configured)


@contextlib.contextmanager
def naming(keys: dict[str, str], what: str = "") -> Iterator[None]:
    """Add the config keys behind the quantities a numerical error names.

    The numerics speak of ``R``, ``V``, ``P_0``; the stage knows which key fed each:
    ``naming({"R": "design.control_weight"})`` turns "R must be positive definite" into
    "R must be positive definite (R = design.control_weight)"; ``what`` prefixes the message
    (e.g. the controller being built).
    """
    try:
        yield
    except NumericalError as err:
        text = str(err)
        named = [f"{sym} = {key}" for sym, key in keys.items()
                 if re.search(rf"(?<![\w']){re.escape(sym)}(?![\w'])", text)]
        prefix = f"{what}: " if what else ""
        raise NumericalError(prefix + text + (f" ({'; '.join(named)})" if named else "")) from err


@contextlib.contextmanager
def run_directory(run_dir: str | Path, create: bool, progress: Progress = QUIET) -> Iterator[Path]:
    """The run directory, checked and locked for writing (:func:`soc_cli.rundir.writer_lock`),
    what dead writers left repaired; created only when ``create`` (and removed again, with any
    parent it created, if the stage fails before leaving a file in it)."""
    run_dir = Path(run_dir)
    for parent in [run_dir, *run_dir.parents]:
        if parent.exists() and not parent.is_dir():
            what = "exists and is not a directory" if parent == run_dir else f"{parent} is a file, not a directory"
            raise ConfigError(f"--run-dir {run_dir}: {what}")
        if parent.exists():
            break
    made: list[Path] = []
    if not run_dir.exists():
        if not create:
            raise ArtifactError(f"--run-dir {run_dir}: the directory does not exist; run `soc optimize` "
                                f"with this --run-dir first (or `soc run`)")
        missing = [p for p in [run_dir, *run_dir.parents] if not p.exists()]
        try:
            run_dir.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise ConfigError(f"--run-dir {run_dir}: cannot be created ({err.strerror})") from None
        made = missing  # innermost first
    if not os.access(run_dir, os.W_OK | os.X_OK):
        raise ConfigError(f"--run-dir {run_dir}: is not writable")
    try:
        with writer_lock(run_dir, note=progress.note):
            for note in recover(run_dir):
                progress.note(note)
            yield run_dir
    except BaseException:
        for directory in made:
            try:
                directory.rmdir()  # only if empty
            except OSError:
                break
        raise


def _changed_sections(header: Header, cfg: Config, stage: str) -> list[str]:
    """The sections feeding ``stage`` whose settings differ from those recorded in its artifact,
    the keys only scoring reads left out for a stage that does not score (facts.SCORING_ONLY);
    [] when nothing but such keys changed."""
    sections = list(STAGE[stage].sections)
    try:
        old = load_yaml_text(header.attrs["config_yaml"], f"{header.path}: config_yaml", ArtifactError) or {}
    except ArtifactError:
        return sections
    new = cfg.resolved()
    if not isinstance(old, dict) or all(old.get(s) == new.get(s) for s in sections):
        return sections   # the hash moved for a reason the recorded settings do not show
    return [s for s in sections if _feeding(stage, s, old.get(s)) != _feeding(stage, s, new.get(s))]


def _feeding(stage: str, section: str, values: Any) -> str:
    """Canonical JSON of a section's settings as far as they feed ``stage`` (as section_hash does)."""
    if isinstance(values, dict):
        ignored = set(GUARDS.get(section, ())) | (set() if STAGE[stage].scores else set(SCORING_ONLY.get(section, ())))
        values = {k: v for k, v in values.items() if k not in ignored}
    return json.dumps(values, sort_keys=True)


def staleness(cfg: Config, run_dir: Path, header: Header, hashes: dict[Path, str] | None = None) -> str | None:
    """Why an artifact is stale against ``cfg`` and the files in ``run_dir``, or None if fresh.

    An artifact made with command-line overrides (``soc optimize --seed 5``) is fresh when the
    config with those same overrides is the one it was made from.
    """
    stage = BY_KIND[header.kind].name
    hashes = {} if hashes is None else hashes
    made_from = cfg
    if header.overrides:
        try:
            made_from = cfg.with_overrides(header.overrides)
        except ConfigError:
            return f"its command-line overrides {overrides_text(header.overrides)} no longer apply to this config"
    if header.config_sha256 != section_hash(made_from, stage):
        why = _file_staleness(header, made_from, stage)
        if why is not None:
            return why
        changed = _changed_sections(header, made_from, stage)
        if changed:   # else only keys this stage does not read changed (facts.SCORING_ONLY)
            return f"config section{'s' if len(changed) > 1 else ''} {', '.join(changed)} changed since it was made"
    for name, sha in header.upstream.items():
        if _sha(run_dir / name, hashes) != sha:
            return f"it was made from another {name} than the one in {run_dir}"
    return None


def _section_files(cfg: Config, stage: str) -> dict[str, dict[str, str]]:
    """The files the sections feeding ``stage`` name (facts.SECTION_FILES): section -> file -> sha256."""
    files = {s: cfg.section_files(s) for s in STAGE[stage].sections if s in SECTION_FILES}
    return {s: f for s, f in files.items() if f}


def _file_staleness(header: Header, cfg: Config, stage: str) -> str | None:
    """The file a section names whose contents changed since the artifact was made (same name,
    another sha256), or one it names now that the artifact did not record with the same
    settings (made before soc recorded the files); None: the settings themselves changed."""
    recorded, current = header.files, _section_files(cfg, stage)
    for section, files in current.items():
        for name, sha in files.items():
            key = " or ".join(f"{section}.{k}" for k in SECTION_FILES[section])
            was = recorded.get(section, {}).get(name)
            if was is not None and was != sha:
                return f"file {name} ({key}) changed since it was made"
            if was is None and _changed_sections(header, cfg, stage) == list(STAGE[stage].sections):
                return f"file {name} ({key}) is not recorded in it (made before soc recorded the files a config names)"
    return None


def _sha(path: Path, hashes: dict[Path, str]) -> str:
    """The file's sha256 ("" if it is missing), hashed once per stage run (files can be GBs)."""
    if path not in hashes:
        hashes[path] = file_sha256(path) if path.is_file() else ""
    return hashes[path]


def overrides_text(overrides: dict[str, Any]) -> str:
    """``optimize.seed = 5, evaluate.runs = 100``."""
    return ", ".join(f"{k} = {v!r}" for k, v in overrides.items())


def _refresh_hint(stale: StageFacts, stage: str) -> str:
    """`soc optimize`, then `soc identify`: what refreshes ``stale`` before ``stage`` can run."""
    between = [s for s in STAGES if stale in ancestors(s.name) and s in ancestors(stage)]
    hint = f"rerun `{stale.command}`"
    if between:
        hint += ", then " + ", ".join(f"`{s.command}`" for s in between)
    return hint + " (or `soc run`)"


def provenance_staleness(run_dir: Path, header: Header, code: dict[str, str] | None,
                         hashes: dict[Path, str] | None = None) -> str | None:
    """Why an artifact is stale beyond its config and upstream files, or None: the model's code
    changed (``code``, :func:`~.model_code.model_code`; None skips the check), or the file is
    not the one soc published here (``manifest.json``). A file whose datasets are damaged is
    an ArtifactError naming the dataset (never a mere staleness that ``--force`` accepts)."""
    hashes = {} if hashes is None else hashes
    if code is not None:
        why = code_staleness(header.model_code, code)
        if why is not None:
            return why
    name = header.path.name
    expected = published(run_dir).get(name)
    if expected is None or _sha(header.path, hashes) == expected:
        return None
    verify_artifact(header.path, header.kind)
    return (f"it is not the {name} soc published here (its sha256 differs from the one {MANIFEST} records): "
            "another program changed or replaced it")


def set_staleness(run_dir: Path, stage: str) -> str | None:
    """Why the rest of a stage's published set (evaluate: ``summary.json``) no longer goes with
    its artifact, or None. Figures and report.md are not checked (``soc report`` redraws them)."""
    members = published(run_dir)
    artifact = STAGE[stage].filename
    for rel, sha in members.items():
        if rel == artifact or not rel.endswith(".json") or "/" in rel or rel == MANIFEST:
            continue
        if not _belongs(rel, stage):
            continue
        path = run_dir / rel
        if not path.is_file():
            return f"{rel}, published with it, is missing"
        if file_sha256(path) != sha:
            return f"{rel} is not the one published with it (changed since)"
    return None


_SET_FILES = {"evaluate": ("summary.json", "report.md", "figures/")}


def _belongs(rel: str, stage: str) -> bool:
    return any(rel == f or (f.endswith("/") and rel.startswith(f)) for f in _SET_FILES.get(stage, ()))


def check_chain(cfg: Config, run_dir: Path, stage: str, force: bool = False, progress: Progress = QUIET,
                hashes: dict[Path, str] | None = None,
                code: dict[str, str] | None = None) -> tuple[dict[str, Header], list[str]]:
    """Check every artifact ``stage`` depends on, transitively, furthest upstream first.

    Returns the headers by kind and the staleness messages that ``force`` accepted. Without
    ``force`` the first stale artifact is an ArtifactError naming it and the command that
    refreshes it. Missing or damaged artifacts are refused even with ``force``. ``code``: the
    model's code now (:func:`~.model_code.model_code`), checked against each artifact's.
    """
    headers: dict[str, Header] = {}
    forced: list[str] = []
    hashes = {} if hashes is None else hashes   # the files' hashes, for the caller to reuse
    for facts in ancestors(stage):
        header = read_header(run_dir / facts.filename, facts.kind)
        why = staleness(cfg, run_dir, header, hashes) or provenance_staleness(run_dir, header, code, hashes)
        if why is not None:
            message = f"{header.path}: stale — {why}"
            if not force:
                raise ArtifactError(f"{message}; {_refresh_hint(facts, stage)}, or pass --force to use it anyway")
            progress.note(f"soc {stage}: warning: {message}; --force: using it anyway")
            forced.append(message)
        headers[facts.kind] = header
    return headers, forced


def expect_shapes(artifact: Artifact, shapes: dict[str, tuple[int, ...]], source: str) -> None:
    """Refuse an artifact whose datasets do not fit the config, the model or another artifact."""
    for name, shape in shapes.items():
        found = tuple(np.shape(artifact[name]))
        if found != tuple(shape):
            raise ArtifactError(
                f"{artifact.path}: dataset {name!r} has shape {found}, expected {tuple(shape)} from {source}; "
                f"rerun `{BY_KIND[artifact.kind].command}`"
            )


@dataclass
class StageContext:
    """What a stage's compute step is given (after every check has passed)."""

    stage: str
    cfg: Config
    run_dir: Path
    model: CheckedModel
    problem: Problem
    progress: Progress
    headers: dict[str, Header]
    forced: list[str]
    t0: float
    hashes: dict[Path, str] = field(default_factory=dict)   # upstream files hashed by check_chain
    executor: Executor | None = None   # where the stage's independent rollouts run (run_stage: always one)
    code: dict[str, str] | None = None  # the model's code (file -> sha256), recorded in the provenance
    _read: dict[str, Artifact] = field(default_factory=dict)
    _model_mark: float = 0.0           # the executor's model seconds when the stage began
    _spills: list[SpillFile] = field(default_factory=list)

    def spill_file(self) -> SpillFile:
        """A SpillFile in the run directory for this stage's large results: it becomes the
        artifact, or run_stage removes it when the stage ends (published or not)."""
        spill = SpillFile(self.run_dir)
        self._spills.append(spill)
        return spill

    def discard_spills(self) -> None:
        """Remove this stage's spill files that did not become its artifact."""
        while self._spills:
            self._spills.pop().discard()

    def __post_init__(self) -> None:
        self._model_mark = self._model_total()

    def _model_total(self) -> float:
        if self.executor is not None:
            return float(self.executor.model_seconds())
        return float(getattr(self.model, "model_seconds", 0.0))

    @property
    def path(self) -> Path:
        """Where this stage's artifact goes."""
        return self.run_dir / STAGE[self.stage].filename

    def read(self, kind: str, on_disk: tuple[str, ...] = ()) -> Artifact:
        """An upstream artifact, read and validated (once); its hash is that of the bytes read.
        ``on_disk``: datasets the stage does not need, left on disk (:func:`read_artifact`)."""
        if kind not in self._read:
            name = BY_KIND[kind].filename
            self._read[kind] = read_artifact(self.run_dir / name, kind, published=published(self.run_dir).get(name),
                                             on_disk=on_disk)
        return self._read[kind]

    def _upstream_sha(self, kind: str) -> str:
        path = self.run_dir / BY_KIND[kind].filename
        art = self._read.get(kind)
        if art is None:
            return _sha(path, self.hashes)
        checked = self.hashes.get(path)
        if checked is not None and art.sha256 != checked:
            raise ArtifactError(f"{path}: changed while soc {self.stage} ran (the file checked is not the one read: "
                                f"another program replaced it); rerun `soc {self.stage}`")
        return art.sha256

    def provenance(self, seed: int | None) -> Provenance:
        """Provenance of this stage's artifact; ``seed`` None = the seed of the chain above."""
        if seed is None:
            seed = next((h.seed for h in self.headers.values() if h.seed is not None), None)
        direct = STAGE[self.stage].upstream
        return Provenance(
            config_yaml=self.cfg.to_yaml(),
            config_sha256=section_hash(self.cfg, self.stage),
            seed=seed,
            upstream_sha256={BY_KIND[k].filename: self._upstream_sha(k) for k in direct},
            overrides=self.cfg.overrides,
            forced=tuple(self.forced),
            environment=environment(),
            model_sha256=self.code,
            files_sha256=_section_files(self.cfg, self.stage) or None,
        )

    def seconds(self) -> float:
        return time.perf_counter() - self.t0

    def model_seconds(self) -> float:
        """Seconds inside the model's ``step`` and ``observe`` since the stage began, here and on
        the executor's workers (summed over workers: it may exceed :meth:`seconds` on several)."""
        return self._model_total() - self._model_mark


@contextlib.contextmanager
def blas_threads() -> Iterator[None]:
    """BLAS single-threaded while a stage runs, unless ``SOC_BLAS_THREADS`` says otherwise.

    The stages' linear algebra is many small matrices (Hankel SVDs, Riccati steps, EnKF updates)
    and memory-bound products; a threaded BLAS gains little there and spins when the other cores
    are busy (measured: TV-ERA's 251 SVDs of 75 x 75 took 8.5 s instead of 0.33 s with the second
    core taken). Parallel work comes from batching and executors instead (their workers keep the
    same limit, :func:`soc_cli.executors.blas_thread_count`).
    """
    with threadpool_limits(blas_thread_count(), user_api="blas"):
        yield


def environment() -> dict[str, str]:
    """What produced the numbers, beyond the config: library versions and the built-in models'
    step kernel (numba and LAPACK agree only to rounding)."""
    import platform

    import scipy

    out = {"python": platform.python_version(), "numpy": np.__version__, "scipy": scipy.__version__,
           "soc_kernel": tridiag.kernel()}
    try:
        from importlib.metadata import version

        out["numba"] = version("numba")
    except Exception:  # not installed: the LAPACK kernel is in force anyway
        pass
    return out


Check = Callable[[Config, Problem], None]
Compute = Callable[[StageContext], StageOutput]


def prepare(cfg: Config, checks: list[Check]) -> Problem:
    """Build the model and the problem and run ``checks`` (no artifact is opened)."""
    check_executor(cfg.executor)
    model = build_model(cfg.model, base_dir=cfg.base_dir)
    check_problem(cfg, model)   # the horizon's arrays fit, before the problem allocates them
    problem = build_problem(cfg, model)
    for check in checks:
        check(cfg, problem)
    return problem


def stage_executor(cfg: Config, problem: Problem) -> Executor:
    """The executor of ``cfg.executor`` for the problem's model (its workers start on first need).

    Its automatic chunk is timed on the initial state and the control nearest zero within the
    task's bounds.
    """
    u0 = problem.cost.clip(np.zeros(problem.model.n_u))
    return open_executor(cfg.executor, problem.model, probe=(problem.model.initial_state(), u0))


@contextlib.contextmanager
def _executor_for(cfg: Config, problem: Problem, given: Executor | None) -> Iterator[Executor]:
    """``given``, or the stage's own executor, closed when the stage ends (its workers stopped at
    once when it fails or is interrupted: the artifact is written atomically, so nothing is left
    half-written)."""
    if given is not None:
        yield given
        return
    with stage_executor(cfg, problem) as executor:
        yield executor


def _check_outputs(run_dir: Path, stage: str, force: bool) -> None:
    """Before any work: the stage's outputs can be written there, and its artifact is not one of
    a newer schema (which this soc would destroy) unless ``force``."""
    facts = STAGE[stage]
    path = run_dir / facts.filename
    check_target(path, run_dir)
    for rel in _SET_FILES.get(stage, ()):
        check_target(run_dir / (rel + "x" if rel.endswith("/") else rel), run_dir)
    newer = newer_schema(path, facts.kind)
    if newer is not None and not force:
        raise ArtifactError(f"{path}: made by a newer soc (schema {newer!r}; this soc writes {facts.schema!r}); "
                            f"use that soc, or pass --force to overwrite it")


def release_memory(lasting: bool = True) -> None:
    """Give the memory the process has freed back to the OS (glibc's ``malloc_trim``; nothing
    elsewhere). glibc keeps freed heap memory, fragmented, so a stage's peak stacked on what the
    stages before it had freed: heat2d_1000 cut short peaked at 3.8 GiB in one process, 2.7 GiB
    with this between the stages. First the recycled arrays that nobody holds are let go
    (:func:`soc_cli.numerics.buffers.release`); ``lasting=False`` (within a stage) keeps the
    stage's own lasting ones."""
    buffers.release(lasting)
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):     # not glibc
        pass


# An artifact whose datasets hold more bytes than this is written straight to disk, not built in
# memory first (that build held two more copies of the file: its image and the image's bytes).
DIRECT_BYTES = 256 * 2**20


def _publish(ctx: StageContext, output: StageOutput) -> Path:
    """Write the stage's set: its artifact with provenance, then the rest, published together."""
    facts = STAGE[ctx.stage]
    publication = Publication(ctx.run_dir, ctx.stage, candidates=tuple(output.candidates))
    try:
        provenance = ctx.provenance(output.seed)
        if artifact_nbytes(output.datasets) <= DIRECT_BYTES:     # built in memory, written in one go
            staged = publication.add(facts.filename, build_artifact(facts.kind, output.datasets, output.attrs,
                                                                    provenance))
        else:   # written straight into the staging directory: no in-memory image (and its bytes) of GBs
            # (its fsync and sha256 run while the report is drawn from it: Publication.settle)
            staged = publication.add_file(facts.filename, lambda path: build_artifact_file(
                path, facts.kind, output.datasets, output.attrs, provenance), settle_later=output.render is not None)
        for rel, blob in dict(output.files).items():
            publication.add(rel, blob)
        if output.render is not None:
            # the artifact's sha256, or "" while it is still being made (render reads the file as
            # this process's own: not hashed, not verified)
            for rel, blob in dict(output.render(staged, publication.members.get(facts.filename, ""))).items():
                publication.add(rel, blob)
        gone = publication.publish()
    except BaseException:
        publication.discard()
        raise
    if gone:
        ctx.progress.note(f"{ctx.stage}: removed {', '.join(gone)} of the previous set (this one has none)")
    return ctx.path


def run_stage(stage: str, cfg: Config, run_dir: str | Path, progress: Progress, force: bool,
              check: Check, compute: Compute, problem: Problem | None = None,
              executor: Executor | None = None) -> StageResult:
    """Run one stage in the order of this module's docstring and publish its outputs.

    ``problem``: an already prepared problem (``soc run`` prepares it once for every stage);
    ``executor``: one shared by several stages (else the stage opens and closes its own).
    """
    t0 = time.perf_counter()
    if problem is None:
        problem = prepare(cfg, [check])
    with run_directory(run_dir, create=not STAGE[stage].upstream, progress=progress) as run_dir, blas_threads():
        _check_outputs(run_dir, stage, force)
        code = model_code(problem.model.spec, problem.model.base_dir)
        hashes: dict[Path, str] = {}
        headers, forced = check_chain(cfg, run_dir, stage, force, progress, hashes, code)
        with _executor_for(cfg, problem, executor) as ex:
            before = ex.counts()
            ctx = StageContext(stage, cfg, run_dir, problem.model, problem, progress, headers, forced, t0, hashes,
                               ex, code)
            try:
                output = compute(ctx)
            except BaseException:
                ctx.discard_spills()     # the spill files of a stage that failed
                buffers.release(lasting=True)   # and its lasting arrays (buffers.py)
                raise
            where = ex.describe(since=before)
            if where is not None:
                progress.note(f"{stage}: {where}")
        try:
            path = _publish(ctx, output)
        finally:
            ctx.discard_spills()         # those that did not become the artifact
            release_memory()             # published or not, the stage's lasting arrays too
        return StageResult(path, output.summary, ctx.seconds())
