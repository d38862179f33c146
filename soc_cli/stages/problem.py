"""The problem a config poses on a model, resolved once: cost, bounds, noise, design weights.

:func:`build_problem` turns the config's ``cost``, ``noise`` and ``design`` sections and the
model's sizes, bounds and default cost into one frozen :class:`Problem`. Every stage and the
preflight build it the same way, before any artifact is opened, so a bad value is reported as
itself (naming its key), never as a symptom downstream.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pydantic import ValidationError

from ..config import Config, NoiseSection, resolve_diagonal, resolve_matrix
from ..errors import ConfigError, ModelError, elide
from ..models import CheckedModel
from ..numerics.cost import PerformanceTask, TaskCost

__all__ = ["Problem", "build_problem", "design_weights", "cost_settings", "noise_settings", "GENERIC_COST",
           "COST_KEYS", "NOISE_KEYS"]

# A plugin model without a cost of its own (docs/design.md "Cost defaults"): hold the initial state.
GENERIC_COST: dict[str, Any] = {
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
# Keys of the general task (docs/config.md "cost"): in force only where the config or the model's
# default_cost() sets them, so that a task without them resolves (and records) as before.
TASK_KEYS = ("state_weight", "performance_weight", "performance_target", "control_reference", "rate_weight",
             "performance_lower", "performance_upper", "performance_bounds_window", "rate_limit")
COST_KEYS = tuple(GENERIC_COST) + TASK_KEYS
NOISE_KEYS = tuple(NoiseSection.model_fields)


@dataclass(frozen=True)
class Problem:
    """Everything derived from the config and the model that more than one stage needs.

    Attributes
    ----------
    model : CheckedModel
    N : int, the horizon
    cost : TaskCost (target, weights, band, bounds)
    cost_settings : dict, the cost keys in force (JSON-able; stored as ``cost_resolved``)
    W, W_sqrt : (n_u, n_u) process noise covariance (on the inputs) and a square root; (n_w, n_w)
        for a model with disturbance channels (``n_w``)
    V, V_sqrt : (n_y, n_y) measurement noise covariance and a square root
    initial_var, initial_std : (n_x,) variances and standard deviations of the initial state
    n_w : int or None, the model's disturbance channels (None: the process noise is on the inputs)
    initial_factor : (n_x, r) or None, a factor ``F`` of ``Sigma_0 = F F'`` (``initial_cov: model``,
        the model's ``initial_spread()``, or a full matrix); None: ``Sigma_0`` is diagonal
    Q_y, R, Q_f : design weights (n_y x n_y, n_u x n_u, n_y x n_y), the task's where the config
        leaves them null (:func:`design_weights`)
    design_initial_cov : float, P_0 = design_initial_cov * I_r of the ROM filter
    round : the round of ``soc run``'s planning for ``cost.band_probability`` (stages/chance.py:
        its planning offset), or None outside the rounds
    """

    model: CheckedModel
    N: int
    cost: TaskCost
    cost_settings: dict[str, Any]
    W: np.ndarray
    W_sqrt: np.ndarray
    V: np.ndarray
    V_sqrt: np.ndarray
    initial_var: np.ndarray
    initial_std: np.ndarray
    Q_y: np.ndarray
    R: np.ndarray
    Q_f: np.ndarray
    design_initial_cov: float
    n_w: int | None = None
    initial_factor: np.ndarray | None = None
    round: Any = None


def _plain(value: Any) -> Any:
    return value.tolist() if isinstance(value, np.ndarray) else value


def cost_settings(cfg: Config, model: CheckedModel) -> dict[str, Any]:
    """The cost keys in force, each layer over the one before:

    the generic default, the model's own bounds (``u_lower``/``u_upper`` attributes), the
    model's ``default_cost()``, then the keys the config's cost section sets.
    """
    base = model.default_cost()
    if base is not None:
        unknown = set(base) - set(COST_KEYS)
        if unknown:
            raise ModelError(f"model {model.label}: default_cost() has unknown keys {sorted(unknown)}; "
                              f"expected some of: {', '.join(COST_KEYS)}")
    bounds = {k: _plain(getattr(model, k)) for k in ("u_lower", "u_upper") if getattr(model, k) is not None}
    merged = {**GENERIC_COST, **bounds, **{k: _plain(v) for k, v in (base or {}).items()}}
    merged.update({k: getattr(cfg.cost, k) for k in cfg.cost.model_fields_set})
    return merged


def _vector(value: Any, n: int, key: str) -> np.ndarray | None:
    if value is None:
        return None
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"{key}: expected a scalar or a list of {n} numbers, got {value!r}") from None
    if arr.ndim == 0:
        return np.full(n, float(arr))
    if arr.shape != (n,):
        raise ConfigError(f"{key}: expected a scalar or a list of {n}, got a list of {arr.size}")
    if not np.isfinite(arr).all():
        raise ConfigError(f"{key}: must be finite, got {value!r}")
    return arr


def _rate_limit(value: Any, n_u: int) -> np.ndarray | None:
    """The largest ``|u_k - u_{k-1}|`` per input (n_u,), ``inf`` where none; None when no input
    has one (the config's type already refused values <= 0 and NaN)."""
    if value is None:
        return None
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 1 and arr.shape != (n_u,):
        raise ConfigError(f"cost.rate_limit: expected a number or a list of {n_u}, got a list of {arr.size}")
    arr = np.broadcast_to(arr, (n_u,)).copy()
    return None if np.all(np.isinf(arr)) else arr


def _state_weight(value: Any, model: CheckedModel, on_performance: bool) -> float | np.ndarray:
    """``q``: a scalar, ``(n_x,)`` weights, or a region's weights scaled to mean 1 over the states
    (so the state term is the region's weighted mean square); null: 1, or 0 with a task on the
    performance outputs."""
    if value is None:
        return 0.0 if on_performance else 1.0
    if isinstance(value, str):
        regions = model.regions
        if value not in regions:
            offered = f"the model offers: {', '.join(sorted(regions))}" if regions else \
                "the model has no regions attribute (docs/models.md)"
            raise ConfigError(f"cost.state_weight: no region {value!r}; {offered}")
        g = regions[value]
        return g * (model.n_x / float(g.sum()))
    q = _vector(value, model.n_x, "cost.state_weight")
    if np.ndim(value) == 0:
        return float(value)
    if np.any(q < 0) or not np.any(q > 0):
        raise ConfigError("cost.state_weight: weights must be >= 0, not all 0 (leave it out, or give 0, for none)")
    return q


def _performance_target(value: Any, n_z: int, N: int, dt: float, base_dir) -> np.ndarray:
    """``r_k`` (N, n_z): a number, a list of n_z, a time table ``[[t, z_1..z_nz], ...]`` (or a
    CSV/NPY file of one beside the config), interpolated linearly to ``t_k = k dt`` and held
    constant outside the table."""
    key = "cost.performance_target"
    if value is None:
        return np.zeros((N, n_z))
    if isinstance(value, str):
        # where Config.data_file looks (its sha256 is in the provenance: Config.section_files)
        path = Path(value) if base_dir is None or Path(value).is_absolute() else Path(base_dir) / value
        if not path.is_file():
            raise ConfigError(f"{key}: file {value!r} not found (looked in {path.parent})")
        try:
            table = np.load(path) if path.suffix == ".npy" else np.loadtxt(path, delimiter=",", ndmin=2)
        except (OSError, ValueError) as err:
            raise ConfigError(f"{key}: cannot read {path.name} as a table of rows [t, z_1..z_{n_z}] ({err})") from None
        value = np.asarray(table, float)
    arr = np.asarray(value, float)
    if arr.ndim == 0 or arr.ndim == 1:
        vec = _vector(arr if arr.ndim else float(arr), n_z, key)
        return np.repeat(vec[None], N, axis=0)
    if arr.ndim != 2 or arr.shape[1] != n_z + 1 or arr.shape[0] < 1:
        raise ConfigError(f"{key}: a time table needs rows [t, z_1..z_{n_z}] ({n_z + 1} numbers each), "
                          f"got shape {arr.shape}")
    if not np.isfinite(arr).all() or np.any(np.diff(arr[:, 0]) <= 0):
        raise ConfigError(f"{key}: the table's times must be finite and increasing")
    t = np.arange(N) * dt
    return np.stack([np.interp(t, arr[:, 0], arr[:, 1 + i]) for i in range(n_z)], axis=1)


def _performance_task(cfg: Config, model: CheckedModel, merged: dict[str, Any], N: int):
    """The performance part of the task, or None when the task names no performance key."""
    keys = ("performance_weight", "performance_target", "performance_lower", "performance_upper")
    given = [k for k in keys if merged.get(k) is not None]
    if not given:
        return None
    if not model.has_performance:
        raise ConfigError(f"cost.{given[0]}: the model has no performance outputs (an optional method "
                          "performance(x, u) -> (B, n_z), docs/models.md)")
    n_z = model.n_z
    weight = resolve_matrix(merged.get("performance_weight") or 0.0, n_z, "cost.performance_weight",
                            definite="psd")
    target = _performance_target(merged.get("performance_target"), n_z, N, model.dt, cfg.base_dir)
    lower = _vector(merged.get("performance_lower"), n_z, "cost.performance_lower")
    upper = _vector(merged.get("performance_upper"), n_z, "cost.performance_upper")
    if lower is not None and upper is not None and np.any(lower > upper):
        raise ConfigError("cost.performance_lower: must not exceed cost.performance_upper")
    return PerformanceTask(weight, target, lower, upper, merged.get("performance_bounds_window") == "hold")


def _task_cost(cfg: Config, model: CheckedModel, merged: dict[str, Any]) -> TaskCost:
    for key in ("target", "hold_start", "transient_weight", "hold_weight", "control_weight", "covariance_weight"):
        if merged[key] is None:
            raise ConfigError(f"cost.{key}: must be given (null is only for u_lower, u_upper and band)")
    N = cfg.horizon.steps
    perf = _performance_task(cfg, model, merged, N)
    q = _state_weight(merged.get("state_weight"), model, perf is not None and perf.weighted)
    cw = merged["control_weight"]
    control = float(cw) if np.ndim(cw) == 0 else resolve_matrix(cw, model.n_u, "cost.control_weight", definite="psd")
    ref = _vector(merged.get("control_reference"), model.n_u, "cost.control_reference")
    rate = merged.get("rate_weight")
    rate = None if rate is None else resolve_matrix(rate, model.n_u, "cost.rate_weight", definite="psd")
    rate_limit = _rate_limit(merged.get("rate_limit"), model.n_u)
    target = merged["target"]
    target_vec = model.initial_state() if isinstance(target, str) else _vector(target, model.n_x, "cost.target")
    lower = _vector(merged["u_lower"], model.n_u, "cost.u_lower")
    upper = _vector(merged["u_upper"], model.n_u, "cost.u_upper")
    if lower is not None and upper is not None and np.any(lower > upper):
        raise ConfigError("cost.u_lower: must not exceed cost.u_upper")
    hold_start = merged["hold_start"]
    if hold_start > N * model.dt:
        raise ConfigError(f"cost.hold_start: must be within the horizon [0, {N * model.dt:g}] s, got {hold_start!r}")
    return TaskCost.build(
        target=target_vec, N=N, dt=model.dt, hold_start=float(hold_start),
        transient_weight=merged["transient_weight"], hold_weight=merged["hold_weight"],
        control_weight=control, covariance_weight=merged["covariance_weight"],
        band=merged["band"], u_lower=lower, u_upper=upper, state_weight=q,
        control_reference=ref, rate_weight=rate, performance=perf, rate_limit=rate_limit,
    )


def _sqrt(M: np.ndarray) -> np.ndarray:
    """A square root ``S`` with ``S S' = M`` of a PSD matrix (eigen-decomposition)."""
    vals, vecs = np.linalg.eigh(M)
    return vecs * np.sqrt(np.clip(vals, 0.0, None))


def build_problem(cfg: Config, model: CheckedModel) -> Problem:
    """Resolve the config against the model (ConfigError naming the key on any bad value)."""
    if cfg.horizon.steps < 2:
        raise ConfigError("horizon.steps: must be at least 2")
    merged = cost_settings(cfg, model)
    cost = _task_cost(cfg, model, merged)
    noise, keys = noise_settings(cfg, model)
    n_w = model.n_w
    channels = model.n_u if n_w is None else n_w
    W = resolve_matrix(noise["process_cov"], channels, keys["process_cov"], definite="psd")
    V = resolve_matrix(noise["measurement_cov"], model.n_y, keys["measurement_cov"], definite="pd")
    initial_var, factor = _initial(noise["initial_cov"], model, keys["initial_cov"])
    return Problem(
        model=model, N=cfg.horizon.steps, cost=cost, cost_settings=merged,
        W=W, W_sqrt=_sqrt(W), V=V, V_sqrt=_sqrt(V),
        initial_var=initial_var, initial_std=np.sqrt(initial_var),
        **design_weights(cfg, model, cost),
        design_initial_cov=float(cfg.design.initial_cov),
        n_w=n_w, initial_factor=factor,
    )


def noise_settings(cfg: Config, model: CheckedModel) -> tuple[dict[str, Any], dict[str, str]]:
    """The noise keys in force, and how messages name each: the config's where it sets them,
    else the model's ``default_noise()`` (checked as the config's would be, naming the model),
    else the defaults of :class:`~soc_cli.config.NoiseSection`.

    With disturbance channels (the model's ``n_w``) ``process_cov`` is n_w-sized; its name in
    messages says so.
    """
    given = cfg.noise.model_fields_set
    out = {k: getattr(cfg.noise, k) for k in NOISE_KEYS}
    keys = {k: f"noise.{k}" for k in NOISE_KEYS}
    base = model.default_noise()
    if base:
        unknown = sorted(set(base) - set(NOISE_KEYS))
        if unknown:
            raise ModelError(f"model {model.label}: default_noise() has unknown keys {unknown}; "
                             f"expected some of: {', '.join(NOISE_KEYS)}")
        try:
            checked = NoiseSection.model_validate({k: _plain(v) for k, v in base.items()})
        except ValidationError as err:
            first = err.errors()[0]
            where = ".".join(str(p) for p in first["loc"][:1])
            raise ModelError(f"model {model.label}: default_noise()['{where}']: {first['msg']}, "
                             f"got {elide(_plain(base.get(where)))}") from None
        for k in base:
            if k not in given:
                out[k] = getattr(checked, k)
                keys[k] = f"noise.{k} (from the model's default_noise())"
    if model.n_w is not None:
        keys["process_cov"] += f" (n_w = {model.n_w} disturbance channels of the model)"
    return out, keys


def _initial(spec: Any, model: CheckedModel, key: str) -> tuple[np.ndarray, np.ndarray | None]:
    """``Sigma_0`` as its diagonal ``(n_x,)`` and, where it is not diagonal, a factor ``F (n_x, r)``
    with ``Sigma_0 = F F'``: ``model`` takes the model's ``initial_spread()`` (never formed as
    ``n_x x n_x``); a full matrix (given in the config, so small) is factored."""
    if isinstance(spec, str):
        F = model.initial_spread()
        return np.einsum("ij,ij->i", F, F), F
    if np.ndim(spec) == 2:
        M = resolve_matrix(spec, model.n_x, key, definite="psd")
        F = _sqrt(M)
        F.setflags(write=False)
        return np.diag(M).copy(), F
    return resolve_diagonal(spec, model.n_x, key), None


def design_weights(cfg: Config, model: CheckedModel, cost: TaskCost) -> dict[str, np.ndarray]:
    """The design's ``Q_y``, ``R``, ``Q_f``: the config's where it sets them, else the task's.

    ``R = cost.control_weight I`` (the task charges ``control_weight ||u||^2``); ``Q_y = Q_f = 0``
    with performance outputs (the task's state weight reaches the ROM through ``C_z``), else
    ``I / n_y``: the task's mean over states read as a mean over the sensors (and
    ``design.weight_schedule`` then follows the task's schedule, see the config).
    """
    d = cfg.design
    # The model's performance outputs carry the task to the ROM (C_z, D_z) where the task is
    # stated on them alone; the sensors stand in for the states otherwise.
    through_z = cfg.identify.performance_outputs is not None or (cost.on_performance and not np.any(cost.weights))
    sensors = 0.0 if through_z else 1.0 / model.n_y
    follows = "(null: {})"
    task_R = cost.control_weight if cost.control_matrix is None else cost.control_matrix
    return {
        "Q_y": resolve_matrix(sensors if d.output_weight is None else d.output_weight, model.n_y,
                              "design.output_weight", definite="psd"),
        "R": resolve_matrix(task_R if d.control_weight is None else d.control_weight, model.n_u,
                            "design.control_weight" if d.control_weight is not None
                            else f"design.control_weight {follows.format('the task cost.control_weight')}",
                            # a task on performance outputs adds D_z' W_z D_z: the design checks the sum
                            definite="psd" if d.control_weight is None and cost.on_performance else "pd"),
        "Q_f": resolve_matrix(sensors if d.terminal_weight is None else d.terminal_weight, model.n_y,
                              "design.terminal_weight", definite="psd"),
    }
