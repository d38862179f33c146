"""What every stage shares: run directories, provenance, upstream checks, cost resolution."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from ..artifacts import (FILENAMES, STAGE_OF, Artifact, Provenance, clean_temporaries, file_sha256,
                         read_artifact)
from ..config import STAGE_SECTIONS, Config, resolve_matrix, section_hash
from ..errors import ArtifactError, ConfigError
from ..models import CheckedModel
from ..numerics.cost import TaskCost

__all__ = ["cost_settings", "expect_shapes", "prepare_run_dir", "provenance", "load_upstream", "resolve_cost", "GENERIC_COST",
           "matrix_sqrt", "batch_limit", "UPSTREAM"]

# Which artifacts each stage reads.
UPSTREAM: dict[str, tuple[str, ...]] = {
    "optimize": (),
    "identify": ("nominal",),
    "design": ("rom",),
    "evaluate": ("nominal", "rom", "gains"),
}

# A plugin model without a cost of its own (DESIGN.md "Cost defaults"): hold the initial state.
GENERIC_COST = {
    "target": "initial",
    "hold_start": 0.0,
    "transient_weight": 1.0,
    "hold_weight": 1.0,
    "control_weight": 1.0e-3,
    "covariance_weight": 0.0,
    "u_lower": None,
    "u_upper": None,
    "band": None,
}

# Memory budget of one batched model call when a stage's batch_size is not set.
_BATCH_BYTES = 512 * 2**20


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


def prepare_run_dir(run_dir: str | Path) -> Path:
    """Create the run directory if needed; refuse one that is a file or not writable."""
    run_dir = Path(run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise ConfigError(f"--run-dir {run_dir}: exists and is not a directory")
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConfigError(f"--run-dir {run_dir}: cannot be created ({err.strerror})") from None
    if not os.access(run_dir, os.W_OK | os.X_OK):
        raise ConfigError(f"--run-dir {run_dir}: is not writable")
    clean_temporaries(run_dir)
    return run_dir


def provenance(cfg: Config, stage: str, upstream: dict[str, Artifact], seed: int | None) -> Provenance:
    return Provenance(
        config_yaml=cfg.to_yaml(),
        config_sha256=section_hash(cfg, stage),
        seed=seed,
        upstream_sha256={a.path.name: file_sha256(a.path) for a in upstream.values()},
    )


def _changed_sections(artifact: Artifact, cfg: Config, stage: str) -> list[str]:
    try:
        old = yaml.safe_load(artifact.attrs["config_yaml"]) or {}
    except yaml.YAMLError:
        return list(STAGE_SECTIONS[stage])
    new = cfg.resolved()
    return [s for s in STAGE_SECTIONS[stage] if old.get(s) != new.get(s)]


def check_fresh(artifact: Artifact, cfg: Config, run_dir: Path) -> None:
    """Refuse an artifact made from other config sections or other upstream artifacts."""
    stage = STAGE_OF[artifact.kind]
    if artifact.attrs["config_sha256"] != section_hash(cfg, stage):
        changed = _changed_sections(artifact, cfg, stage) or list(STAGE_SECTIONS[stage])
        raise ArtifactError(
            f"{artifact.path}: stale — config section{'s' if len(changed) > 1 else ''} "
            f"{', '.join(changed)} changed since it was made; rerun `soc {stage}` (or `soc run`)"
        )
    for name, sha in artifact.upstream.items():
        up = run_dir / name
        if not up.is_file() or file_sha256(up) != sha:
            raise ArtifactError(
                f"{artifact.path}: stale — it was made from another {name} than the one in {run_dir}; "
                f"rerun `soc {stage}` (or `soc run`)"
            )


def load_upstream(cfg: Config, run_dir: Path, stage: str) -> dict[str, Artifact]:
    """Read and freshness-check every artifact ``stage`` depends on."""
    out = {}
    for kind in UPSTREAM[stage]:
        art = read_artifact(run_dir / FILENAMES[kind], kind)
        check_fresh(art, cfg, run_dir)
        out[kind] = art
    return out


def expect_shapes(artifact: Artifact, shapes: dict[str, tuple[int, ...]], source: str) -> None:
    """Refuse an artifact whose datasets do not fit the config, the model or another artifact."""
    for name, shape in shapes.items():
        found = tuple(np.shape(artifact[name]))
        if found != tuple(shape):
            raise ArtifactError(
                f"{artifact.path}: dataset {name!r} has shape {found}, expected {tuple(shape)} from {source}; "
                f"rerun `soc {STAGE_OF[artifact.kind]}`"
            )


def _vector(value, n: int, key: str) -> np.ndarray | None:
    if value is None:
        return None
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        return np.full(n, float(arr))
    if arr.shape != (n,):
        raise ConfigError(f"{key}: expected a scalar or a list of {n}, got a list of {arr.size}")
    return arr


def cost_settings(cfg: Config, model: CheckedModel) -> dict:
    """The cost keys in force: the config's cost section over the model's default (or the
    generic default). Stored in the artifacts as ``cost_resolved``."""
    base = model.default_cost() or dict(GENERIC_COST)
    unknown = set(base) - set(GENERIC_COST)
    if unknown:
        raise ConfigError(f"model {model.label}: default_cost() has unknown keys {sorted(unknown)}")
    merged = {**GENERIC_COST, **base}
    merged.update({k: getattr(cfg.cost, k) for k in cfg.cost.model_fields_set})
    return merged


def resolve_cost(cfg: Config, model: CheckedModel) -> TaskCost:
    """The task cost in force (:func:`cost_settings`), resolved against the model's sizes."""
    merged = cost_settings(cfg, model)
    for key in ("target", "hold_start", "transient_weight", "hold_weight", "control_weight", "covariance_weight"):
        if merged[key] is None:
            raise ConfigError(f"cost.{key}: must be given (null is only for u_lower, u_upper and band)")
    target = merged["target"]
    if isinstance(target, str):  # "initial"
        target_vec = model.initial_state()
    else:
        target_vec = _vector(target, model.n_x, "cost.target")
    lower = _vector(merged["u_lower"], model.n_u, "cost.u_lower")
    upper = _vector(merged["u_upper"], model.n_u, "cost.u_upper")
    if lower is not None and upper is not None and np.any(lower > upper):
        raise ConfigError("cost.u_lower: must not exceed cost.u_upper")
    N = cfg.horizon.steps
    hold_start = merged["hold_start"]
    if hold_start > N * model.dt:
        raise ConfigError(f"cost.hold_start: must be within the horizon [0, {N * model.dt:g}] s, got {hold_start!r}")
    return TaskCost.build(
        target=target_vec, N=N, dt=model.dt, hold_start=float(hold_start),
        transient_weight=merged["transient_weight"], hold_weight=merged["hold_weight"],
        control_weight=merged["control_weight"], covariance_weight=merged["covariance_weight"],
        band=merged["band"], u_lower=lower, u_upper=upper,
    )


def matrix_sqrt(spec, n: int, key: str) -> np.ndarray:
    """A square root ``S`` with ``S S' = M`` of a PSD covariance spec (eigen-decomposition)."""
    M = resolve_matrix(spec, n, key, definite="psd")
    vals, vecs = np.linalg.eigh(M)
    return vecs * np.sqrt(np.clip(vals, 0.0, None))


@dataclass(frozen=True)
class StageResult:
    """What a stage function returns: where it wrote, and a one-paragraph summary for stdout."""

    path: Path
    summary: str
    seconds: float
