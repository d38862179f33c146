"""YAML config -> validated, typed config objects.

Every default of the tool lives here (model-specific cost defaults live with the model and are
merged by :func:`soc_cli.stages.problem.cost_settings`). Choices that name an extension
(``optimize.method``, ``evaluate.controllers``) are checked against its registry
(:data:`soc_cli.numerics.planning.optimize.OPTIMIZERS`, :data:`soc_cli.numerics.control.controllers.CONTROLLERS`).
Unknown keys, wrong types and impossible values are :class:`~soc_cli.errors.ConfigError`
naming the dotted key path and what was expected.
"""

from __future__ import annotations

import difflib
import hashlib
import json
import types
import typing
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal, Union

import numpy as np
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    PrivateAttr,
    StrictBool,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_serializer,
    model_validator,
)

from .errors import ConfigError, elide
from .facts import DEFAULT_MODEL, DEFAULT_MODEL_SOURCE, MODEL_KEYS, SECTION_FILES, STAGE, model_source
from .yamlio import dump_yaml, load_yaml_text

__all__ = [
    "Config",
    "load_config",
    "config_from_dict",
    "section_hash",
    "resolve_matrix",
    "resolve_diagonal",
    "nullable",
]

PosInt = Annotated[int, Field(gt=0, strict=True)]
NonNegInt = Annotated[int, Field(ge=0, strict=True)]
PosFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Finite = Annotated[float, Field(allow_inf_nan=False)]
RateLimit = Annotated[float, Field(gt=0)]      # > 0, .inf allowed (no limit), never NaN


def _int_or(words: tuple[Any, ...], message: str) -> BeforeValidator:
    """Accept an integer (its range checked by the type) or one of ``words``, else ``message``
    (a bool is no integer here, nor is a float or a numeric string)."""

    def check(v: Any) -> Any:
        if isinstance(v, bool) or not (isinstance(v, int) or any(v is w or v == w for w in words)):
            raise ValueError(message)
        return v

    return BeforeValidator(check)


PosIntOrAuto = Annotated[Union[PosInt, Literal["auto"]], _int_or(("auto",), "must be a positive integer or 'auto'")]
NonNegIntAutoOrNull = Annotated[Union[NonNegInt, Literal["auto"], None],
                                _int_or(("auto", None), "must be a non-negative integer, 'auto' or null")]
# A covariance or weight: scalar (times I), list (diagonal) or full matrix; shape checked later,
# when the model's dimensions are known (resolve_matrix).
MatrixSpec = Union[Finite, list[Finite], list[list[Finite]]]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


class ModelSection(_Section):
    """Where the model comes from: exactly one of ``name``, ``factory`` or ``command``.

    ``command`` runs a simulator as a child process over the stdin/stdout protocol of
    :mod:`soc_cli.models.subprocess`; ``timeout_s`` (command only; null = 60 s) bounds the wait
    for each of its replies. None of the three given: the built-in heat1d.
    """

    name: str | None = None
    factory: str | None = None
    command: list[str] | None = None
    params: dict[str, Any] = Field(default_factory=dict)
    timeout_s: PosFloat | None = None

    @model_validator(mode="after")
    def _one_source(self) -> "ModelSection":
        source = model_source({key: getattr(self, key) for key in MODEL_KEYS})  # the rule: facts.MODEL_SOURCES
        if getattr(self, source) is None:
            object.__setattr__(self, DEFAULT_MODEL_SOURCE, DEFAULT_MODEL)
        return self

    @field_validator("factory")
    @classmethod
    def _factory_form(cls, v: str | None) -> str | None:
        if v is not None and (":" not in v or not all(v.rpartition(":")[::2])):
            raise ValueError("must look like 'package.module:callable' or 'path/to/file.py:callable'")
        return v

    @field_validator("command")
    @classmethod
    def _command_form(cls, v: list[str] | None) -> list[str] | None:
        if v is not None and (not v or not all(arg.strip() for arg in v)):
            raise ValueError("must be a non-empty list of non-empty strings: the program, then its arguments")
        return v

    @model_serializer(mode="wrap")
    def _drop_unset_command(self, handler: Any) -> dict[str, Any]:
        # A section without a command dumps (and hashes) as it did before command existed, so
        # artifacts made before it stay fresh.
        data = handler(self)
        for key in ("command", "timeout_s"):
            if data.get(key) is None:
                data.pop(key, None)
        return data


class HorizonSection(_Section):
    steps: PosInt = 250


class NoiseSection(_Section):
    """The noise (docs/config.md "noise"). ``process_cov`` is n_u-sized (on the inputs), or
    n_w-sized for a model that declares disturbance channels ``n_w``; ``initial_cov: model``
    takes the model's ``initial_spread()``. Keys left out take the model's ``default_noise()``
    where it has one (stages.problem), else the defaults here."""

    process_cov: MatrixSpec = 1.0
    measurement_cov: MatrixSpec = 1.0
    initial_cov: Union[MatrixSpec, Literal["model"]] = 0.0


class CostSection(_Section):
    """The belief-space cost (docs/config.md "cost").

    Keys left out take the model's default (heat1d has its own, other models the generic one);
    ``null`` for ``u_lower``, ``u_upper`` or ``band`` means "none".
    """

    target: Finite | list[Finite] | Literal["initial"] | None = None
    hold_start: NonNegFloat | None = None
    transient_weight: NonNegFloat | None = None
    hold_weight: NonNegFloat | None = None
    # A number (R = control_weight I), a list (diagonal) or an n_u x n_u matrix (checked PSD
    # when the cost is resolved).
    control_weight: NonNegFloat | list[Finite] | list[list[Finite]] | None = None
    covariance_weight: NonNegFloat | None = None
    u_lower: Finite | list[Finite] | None = None
    u_upper: Finite | list[Finite] | None = None
    band: PosFloat | None = None
    # The task's per-state weight: a number, a list of n_x, or the name of a region of the
    # model's optional ``regions`` (mean square over the region); null/left out: 1, or 0 when the
    # task is stated on the performance outputs (performance_weight given).
    state_weight: NonNegFloat | list[Finite] | str | None = None
    # The model's performance outputs z = performance(x, u): their weight (number, list or
    # n_z x n_z) and target (number, list of n_z, a time table [[t, z_1..z_nz], ...], or the name
    # of a CSV/NPY file beside the config holding that table), interpolated to the steps.
    performance_weight: MatrixSpec | None = None
    performance_target: Finite | list[Finite] | list[list[Finite]] | str | None = None
    control_reference: Finite | list[Finite] | None = None     # u_ref: the control term charges u - u_ref
    rate_weight: MatrixSpec | None = None                      # R_d on u_k - u_{k-1}
    # The largest |u_k - u_{k-1}| (k >= 1), a number or one per input (.inf: none), held softly by
    # mpc with an exact penalty, counted by rate_violation_fraction.
    rate_limit: RateLimit | list[RateLimit] | None = None
    # Bounds on the performance outputs (held softly by mpc with an exact penalty), over the
    # whole horizon or the hold window only.
    performance_lower: Finite | list[Finite] | None = None
    performance_upper: Finite | list[Finite] | None = None
    performance_bounds_window: Literal["horizon", "hold"] | None = None

    # The band as a chance constraint on the closed loop: `soc run` replans the nominal until the
    # predicted share of runs in band over the hold reaches it (stages/chance.py). null = none.
    band_probability: Annotated[float, Field(gt=0, lt=1, allow_inf_nan=False)] | None = None
    # How the rounds move the planning target: one offset for every state, or per state as well
    # (against the closed loop's predicted mean error in the hold).
    band_offsets: Literal["uniform", "per_state"] = "uniform"

    # The keys whose null means "none" (no bound, no band); null for the others is refused when
    # the cost is resolved (stages.problem), and by with_overrides.
    NULL_MEANS_NONE: ClassVar[tuple[str, ...]] = (
        "u_lower", "u_upper", "band", "band_probability", "state_weight", "performance_weight", "performance_target",
        "control_reference", "rate_weight", "performance_lower", "performance_upper", "performance_bounds_window",
        "rate_limit",
    )


def _choice(value: str, names, what: str) -> str:
    """``value`` if it is one of ``names``, else a ValueError listing them (and the closest)."""
    if value not in names:
        close = difflib.get_close_matches(value, list(names), n=1)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        raise ValueError(f"unknown {what} {value!r}{hint}; expected one of: {', '.join(names)}")
    return value


class OptimizeSection(_Section):
    # auto = the registered method ranked first whose memory fits (numerics.planning.optimize.select_method).
    method: str = "auto"
    max_iter: NonNegInt = 100
    ensemble_size: Annotated[int, Field(ge=2, strict=True)] = 50
    seed: NonNegInt = 0
    # Control parameterization: knots every `knot_spacing` steps, linear in between.
    # null = the method's own: 1 (every control variable) for gd, 10 for the others.
    knot_spacing: PosInt | None = None
    initial_control: Finite | list[Finite] = 0.0
    fd_step: PosFloat = 1.0e-3          # h of the finite-difference gradient
    step_size: PosFloat = 1.0e-4        # alpha of gd
    tol: NonNegFloat = 1.0e-6           # gd: stop when ||projected grad|| < tol; others: their gradient tol
    batch_size: PosInt | None = None    # max rollouts per model.step call; null = from a memory budget

    @field_validator("method")
    @classmethod
    def _method(cls, v: str) -> str:
        from .numerics.planning.optimize import OPTIMIZERS

        return _choice(v, ["auto", *OPTIMIZERS], "method")


class PerformanceOutputs(_Section):
    kind: Literal["pod"] = "pod"
    modes: PosInt = 10


class IdentifySection(_Section):
    impulse: PosFloat = 0.01
    # Hankel block rows and columns; auto = the smallest window (5, 10, ... up to max_window) whose
    # ROM reproduces the measured Markov parameters on lags it was not fitted on (stages.identify).
    p: PosIntOrAuto = 15
    q: PosIntOrAuto = 15
    order: PosIntOrAuto = "auto"
    rank_tol: Annotated[float, Field(gt=0, lt=1, allow_inf_nan=False)] = 1.0e-8
    difference: Literal["forward", "central"] = "forward"
    # Refuse a ROM whose Markov parameters miss the experiments by more than this (relative,
    # Frobenius over all k, j); null accepts any.
    max_markov_error: PosFloat | None = 0.1
    batch_size: PosInt | None = None
    # Lags measured by the impulse experiments: null = every lag; an integer L = each experiment
    # runs L + 1 steps past its impulse (at least p + q - 1, the lags TV-ERA uses); auto = every
    # lag when horizon.steps <= 4 (p + q), else 2 (p + q) (see stages.identify.resolve_max_lag).
    max_lag: NonNegIntAutoOrNull = "auto"
    # Outputs the sensors do not see, identified with them: null = the sensors only; {kind: pod,
    # modes: r} adds z = the first r POD coefficients of the field's deviation (from the impulse
    # experiments' snapshots), weighed in the LQR by the task's state weight, never filtered on.
    performance_outputs: PerformanceOutputs | None = None
    # impulse: one +impulse per channel and time, noise-free differences (today's); random: M
    # experiments of +-impulse random binary inputs at every time, Markov parameters and their
    # standard errors by least squares (numerics.identification.lsq), for noisy outputs.
    experiments: Literal["impulse", "random"] = "impulse"
    # random: M; auto = from markov_tolerance within max_model_steps, else as many model steps as
    # the impulse experiments would take (at least twice the unknowns of one output time).
    experiment_count: PosIntOrAuto = "auto"
    # random: add noise.process_cov to the inputs and noise.measurement_cov to the outputs.
    experiment_noise: StrictBool = False
    experiment_seed: NonNegInt = 0       # random: the inputs', noises' and a stochastic model's seeds
    # random, experiment_count auto: the relative standard error ||std||_F / ||markov||_F to reach
    # (a pilot batch, then M from the 1/sqrt(M) law); null = no target.
    markov_tolerance: PosFloat | None = None
    # random: the experiments' model-step budget; null = 100 times the impulse experiments'.
    max_model_steps: PosInt | None = None
    max_window: Annotated[int, Field(ge=5, strict=True)] = 60   # p, q auto: the largest window tried

    @model_serializer(mode="wrap")
    def _drop_new_defaults(self, handler: Any) -> dict[str, Any]:
        # Keys added with the noisy experiments dump (and hash) only when set away from their
        # defaults, so rom.h5 files made before them stay fresh.
        data = handler(self)
        for key, default in _IDENTIFY_NEW_DEFAULTS.items():
            if key in data and data[key] == default:
                data.pop(key)
        return data


_IDENTIFY_NEW_DEFAULTS = {"experiments": "impulse", "experiment_count": "auto", "experiment_noise": False,
                          "experiment_seed": 0, "markov_tolerance": None, "max_model_steps": None,
                          "max_window": 60}


class DesignSection(_Section):
    # null (the default): from the task. control_weight = the task's control weight (R =
    # cost.control_weight I); output_weight = terminal_weight = 0 with performance outputs (the
    # task's state weight reaches the ROM through C_z), else 1/n_y on the task's schedule.
    output_weight: MatrixSpec | None = None
    control_weight: MatrixSpec | None = None
    terminal_weight: MatrixSpec | None = None
    initial_cov: NonNegFloat = 0.0
    # How the output weight varies in time: constant = Q_y at every step (the paper); task = Q_y
    # times the task's state weight w_k / max_k w_k (light before the hold window, full in it).
    # Left out (or null): task where output_weight follows the task and there are no performance
    # outputs, else constant (resolved at load, so the resolved config records it).
    weight_schedule: Literal["constant", "task"] | None = None
    # The ROM's Kalman filter (and the oracle's) also takes the initial measurement y_0 before
    # u_0 (K[0] = P_0 C_0' (C_0 P_0 C_0' + V)^-1); false: measurements from k = 1 on (the paper's).
    measure_initial: StrictBool = False

    @model_serializer(mode="wrap")
    def _drop_default_measure(self, handler: Any) -> dict[str, Any]:
        # left at false, the section dumps (and hashes) as before the key existed
        data = handler(self)
        if data.get("measure_initial") is False:
            data.pop("measure_initial", None)
        return data


class MPCSection(_Section):
    horizon: PosInt = 10           # steps of the receding-horizon QP (shorter near the end)
    max_iter: PosInt = 200         # iterations of the batched box-QP solver per step
    tol: PosFloat = 1.0e-8         # its stopping tolerance (relative KKT residual)
    # Output bounds (cost.performance_lower/upper): held on the prediction tightened by this many
    # standard deviations of the filter's one-step prediction of z (0: the bounds as given)
    output_margin: NonNegFloat = 0.0

    @model_serializer(mode="wrap")
    def _drop_default_margin(self, handler: Any) -> dict[str, Any]:
        # without output bounds' margin the section dumps (and hashes) as before the key existed
        data = handler(self)
        if data.get("output_margin") == 0.0:
            data.pop("output_margin", None)
        return data


class ReplanSection(_Section):
    trigger: Literal["cost", "innovation"] = "cost"
    threshold: PosFloat = 0.02     # cost: relative deviation of the realized cost; innovation: chi^2 tail probability
    max_replans: NonNegInt = 3     # per run
    min_gap: PosInt = 10           # steps between two replans of a run (and none in the last min_gap)
    block: PosInt = 5              # steps per piecewise-constant control block of a replan
    iterations: PosInt = 3         # Gauss-Newton steps per replan


class EvaluateSection(_Section):
    runs: PosInt = 1000
    seed: NonNegInt = 1
    controllers: list[str] = Field(default_factory=lambda: ["closed_loop", "open_loop"])
    batch_size: PosInt | None = None
    # The full-order oracle's state limit: ~1 GB and ~40 s of Riccati passes at 1000 states and
    # 120 steps (stages.preflight estimates both); null = no limit.
    oracle_max_states: PosInt | None = 1000
    figures: StrictBool = True
    # Clip the applied command to the task's control bounds: auto = true where the task has them.
    saturate: StrictBool | Literal["auto"] = "auto"
    mpc: MPCSection = Field(default_factory=MPCSection)
    replan: ReplanSection = Field(default_factory=ReplanSection)

    @field_validator("controllers")
    @classmethod
    def _unique(cls, v: list[str]) -> list[str]:
        from .numerics.control.controllers import CONTROLLERS

        if not v:
            raise ValueError("list at least one controller")
        if len(set(v)) != len(v):
            raise ValueError(f"controllers are listed twice: {v}")
        for name in v:
            _choice(name, list(CONTROLLERS), "controller")
        return v


class TLSSection(_Section):
    """``executor.tls``: this client's credentials for a ``tls://`` ``executor.address`` (PEM
    files; relative paths are beside the config file; the files are checked when the executor
    opens, soc_cli/executors.py)."""

    ca_file: str                        # the CA that signed the scheduler's and the workers' certificates
    cert: str                           # this client's certificate (it may hold the key too)
    key: str | None = None              # its private key, when not in cert


class ExecutorSection(_Section):
    """Where the independent rollouts run (:data:`soc_cli.executors.EXECUTORS`); no stage's
    freshness hash covers it: where the work ran never changes a result."""

    kind: str = "local"
    address: str | None = None          # dask: a running scheduler; null = a LocalCluster on 127.0.0.1
    workers: PosInt | None = None       # processes/dask: worker count; null = this machine's cores
    chunk: PosIntOrAuto = "auto"   # rollouts per task; auto = from a quick timing of the model
    tls: TLSSection | None = None       # dask with a tls:// address: the client's credentials

    @field_validator("tls")
    @classmethod
    def _tls_address(cls, v: Any, info: ValidationInfo) -> Any:
        address = info.data.get("address")
        if v is not None and not (isinstance(address, str) and address.startswith("tls://")):
            raise ValueError("only with a tls:// executor.address (soc's own LocalCluster makes its own "
                             f"credentials), got address {address!r}")
        return v

    @field_validator("kind")
    @classmethod
    def _kind(cls, v: str) -> str:
        from .executors import EXECUTORS

        return _choice(v, list(EXECUTORS), "executor")

    @field_validator("address", "workers", "chunk")
    @classmethod
    def _fits_kind(cls, v: Any, info: ValidationInfo) -> Any:
        from .executors import EXECUTORS

        kind = info.data.get("kind")
        if kind is None or v is None or v == "auto":    # a bad kind is reported as itself; defaults fit any
            return v
        if not EXECUTORS[kind].remote:
            raise ValueError(f"only for kind processes or dask (kind {kind} runs everything in this process)")
        if info.field_name == "address" and kind != "dask":
            raise ValueError(f"only for kind dask (the scheduler to connect to), not {kind}")
        if info.field_name == "workers" and info.data.get("address") is not None:
            raise ValueError("the cluster behind executor.address has the workers it has; drop workers")
        return v


class Config(_Section):
    model: ModelSection = Field(default_factory=ModelSection)
    horizon: HorizonSection = Field(default_factory=HorizonSection)
    noise: NoiseSection = Field(default_factory=NoiseSection)
    cost: CostSection = Field(default_factory=CostSection)
    optimize: OptimizeSection = Field(default_factory=OptimizeSection)
    identify: IdentifySection = Field(default_factory=IdentifySection)
    design: DesignSection = Field(default_factory=DesignSection)
    evaluate: EvaluateSection = Field(default_factory=EvaluateSection)
    executor: ExecutorSection = Field(default_factory=ExecutorSection)

    # Not config data (never hashed or stored): where the file was, for plugins beside it, and
    # the command-line overrides applied to it (recorded in every artifact made from it).
    _base_dir: Path | None = PrivateAttr(default=None)
    _overrides: dict[str, Any] = PrivateAttr(default_factory=dict)
    # whether design.weight_schedule was given, or derived at load from the output weight and the
    # performance outputs (_design_schedule): a derived one is derived again after an override
    _schedule_given: bool = PrivateAttr(default=False)

    @model_validator(mode="before")
    @classmethod
    def _design_schedule(cls, data: Any) -> Any:
        """``design.weight_schedule`` left out follows the output weight (DesignSection)."""
        if not isinstance(data, dict):
            return data
        design = data.get("design", {}) if data.get("design") is not None else {}
        identify = data.get("identify") if isinstance(data.get("identify"), dict) else {}
        if not isinstance(design, dict) or design.get("weight_schedule") is not None:
            return data
        from_task = design.get("output_weight") is None and identify.get("performance_outputs") is None
        return {**data, "design": {**design, "weight_schedule": "task" if from_task else "constant"}}

    def __eq__(self, other: object) -> bool:
        """Configs are equal when their settings are (where they came from does not count)."""
        return isinstance(other, Config) and self.model_dump() == other.model_dump()

    def __hash__(self) -> int:
        return hash(json.dumps(self.model_dump(mode="json"), sort_keys=True))

    @property
    def base_dir(self) -> Path | None:
        """The directory of the config file (None for a config built in code)."""
        return self._base_dir

    @property
    def overrides(self) -> dict[str, Any]:
        """The ``section.key -> value`` overrides applied by :meth:`with_overrides`."""
        return dict(self._overrides)

    def data_file(self, name: str) -> Path:
        """Where a file a key names is: ``name`` itself if absolute, else beside the config."""
        return Path(name) if self._base_dir is None or Path(name).is_absolute() else self._base_dir / name

    def section_files(self, section: str) -> dict[str, str]:
        """The files the section's keys name (:data:`soc_cli.facts.SECTION_FILES`): the name as
        given -> sha256 of its bytes; {} when no such key names a file.

        Raises
        ------
        ConfigError
            A named file is missing or unreadable (one line naming the key and the file).
        """
        out: dict[str, str] = {}
        for key in SECTION_FILES.get(section, ()):
            name = getattr(getattr(self, section), key, None)
            if not isinstance(name, str):
                continue
            path = self.data_file(name)
            if not path.is_file():
                raise ConfigError(f"{section}.{key}: file {name!r} not found (looked in {path.parent})")
            try:
                out[name] = hashlib.sha256(path.read_bytes()).hexdigest()
            except OSError as err:
                raise ConfigError(f"{section}.{key}: cannot read file {name!r} ({err.strerror})") from None
        return out

    def resolved(self) -> dict[str, Any]:
        """Plain data of the config, defaults filled in.

        The cost section lists only the keys the user gave: the others come from the model
        (heat1d's own cost, or the generic default), and ``null`` there means "none".
        """
        data = self.model_dump(mode="json")
        data["cost"] = self.cost.model_dump(mode="json", exclude_unset=True)
        return data

    def to_yaml(self) -> str:
        """The resolved config (defaults filled in) as YAML (read back by :func:`~soc_cli.yamlio.load_yaml_text`)."""
        return dump_yaml(self.resolved())

    def with_overrides(self, overrides: dict[str, Any] | None = None, /, **dotted: Any) -> "Config":
        """A validated copy with settings changed: ``cfg.with_overrides({"optimize.seed": 3})``.

        Keys are ``section.key`` (a dict, or keyword arguments with ``__`` for the dot:
        ``with_overrides(optimize__seed=3)``). A value of None sets the key to null, as YAML
        ``null`` does, for the keys that take null (``identify.max_markov_error``,
        ``optimize.knot_spacing``, ``cost.band``, ...); for any other key it is a ConfigError.
        The copy is validated like a file (a bad value raises ConfigError naming the key) and
        remembers the overrides, which every artifact made from it records.
        """
        changes = dict(overrides or {})
        changes.update({k.replace("__", "."): v for k, v in dotted.items()})
        data = self.resolved()
        # the noise keys left out stay left out (a model's default_noise() fills them)
        data["noise"] = self.noise.model_dump(mode="json", exclude_unset=True)
        if not self._schedule_given:
            data["design"]["weight_schedule"] = None   # derived at load: derive it again
        for key, value in changes.items():
            section, dot, name = key.partition(".")
            if not dot or section not in data or not isinstance(data[section], dict) or "." in name:
                raise ConfigError(f"override {key!r}: expected 'section.key' with a section of: {', '.join(data)}")
            known = name in _section_type(Config.model_fields[section].annotation).model_fields
            if value is None and known and not nullable(section, name):   # unknown: validation names it
                raise ConfigError(f"override {key!r}: None (null) is not a value this key takes; "
                                  f"give a value, or leave {key!r} out to keep the config's")
            data[section][name] = value
        out = config_from_dict(data, source="override" if changes else "config")
        out._base_dir = self._base_dir
        out._overrides = {**self._overrides, **changes}
        out._schedule_given = self._schedule_given or changes.get("design.weight_schedule") is not None
        return out


def nullable(section: str, key: str) -> bool:
    """Whether ``section.key`` takes null (an unknown key: False).

    By the key's type; in the cost section, where a key left out takes the model's default,
    only the keys whose null means "none" (:data:`CostSection.NULL_MEANS_NONE`).
    """
    holder = _section_type(Config.model_fields[section].annotation) if section in Config.model_fields else None
    if holder is None or key not in holder.model_fields:
        return False
    if holder is CostSection:
        return key in CostSection.NULL_MEANS_NONE
    return _takes_none(holder.model_fields[key].annotation)


def _takes_none(annotation: Any) -> bool:
    """Whether a field's type admits None (through ``Annotated`` and unions)."""
    if annotation is type(None):
        return True
    origin = typing.get_origin(annotation)
    if origin is Annotated:
        return _takes_none(typing.get_args(annotation)[0])
    return origin in (Union, types.UnionType) and any(_takes_none(a) for a in typing.get_args(annotation))


def section_hash(cfg: Config, stage: str) -> str:
    """sha256 of the canonical JSON of the sections that feed ``stage`` (:data:`soc_cli.facts.STAGES`)."""
    data = cfg.resolved()
    sections = list(STAGE[stage].sections)
    if stage == "identify" and cfg.identify.experiment_noise:
        sections.append("noise")      # the experiments draw the config's own noise
    hashed = {s: data[s] for s in sections}
    files = {s: cfg.section_files(s) for s in sections if s in SECTION_FILES}
    files = {s: f for s, f in files.items() if f}
    if files:   # the contents of the files the sections name (none: the hash is the settings' alone)
        hashed["section_files"] = files
    blob = json.dumps(hashed, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def _key_path(loc: tuple) -> tuple[list[str], type[BaseModel] | None]:
    """The user's key path of a pydantic error location, and the model that holds its last key.

    Walks the config's own structure, so pydantic's union tags (``float``, ``list[float]``,
    ...) never hide, or are mistaken for, a key the user wrote.
    """
    path: list[str] = []
    current: type[BaseModel] | None = Config
    holder: type[BaseModel] | None = None
    for part in loc:
        if isinstance(part, int):
            path.append(f"[{part}]")
            continue
        if current is None:
            continue  # inside a value: union member tags
        holder = current
        path.append(str(part))
        field = current.model_fields.get(str(part))
        annotation = field.annotation if field is not None else None
        current = _section_type(annotation)
    return path, holder


def _section_type(annotation: Any) -> type[BaseModel] | None:
    """The config section class behind a field's annotation (also inside ``Section | None``)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    members = [a for a in typing.get_args(annotation) if isinstance(a, type) and issubclass(a, BaseModel)]
    return members[0] if len(members) == 1 else None


def _most_specific(errors: list[dict]) -> dict:
    """The error to show: value errors before type mismatches, then the deepest location.

    For a union such as a covariance (scalar | list | matrix), pydantic reports every branch;
    the branch whose value is wrong (``[1, nan, 1]``: entry 1 is not finite) says more than
    "not a number" from the scalar branch.
    """
    first_key = _key_path(errors[0]["loc"])[0]
    same = [e for e in errors if _key_path(e["loc"])[0][: len(first_key)] == first_key]
    return min(same, key=lambda e: (e["type"].endswith("_type"), -len(e["loc"])))


def _format_error(err: ValidationError, source: str) -> str:
    first = _most_specific(err.errors())
    parts, holder = _key_path(first["loc"])
    path = "".join(p if p.startswith("[") else f".{p}" for p in parts).lstrip(".") or "(top level)"
    kind = first["type"]
    if kind == "extra_forbidden":
        expected = sorted(holder.model_fields) if holder is not None else []
        close = difflib.get_close_matches(parts[-1], expected, n=1)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        msg = f"{path}: unknown key{hint}; expected one of: {', '.join(expected)}"
    elif kind == "missing":
        msg = f"{path}: required key is missing"
    else:
        text = first["msg"]
        if text.startswith("Value error, "):
            text = text[len("Value error, "):]
        text = text[0].lower() + text[1:]
        got = first.get("input")
        msg = f"{path}: {text}, got {elide(got)}" if not isinstance(got, dict) else f"{path}: {text}"
    more = len({tuple(_key_path(e["loc"])[0]) for e in err.errors()}) - 1
    if more:
        msg += f" (and {more} more problem{'s' if more > 1 else ''})"
    return f"{source}: {msg}"


def config_from_dict(data: Any, source: str = "config") -> Config:
    """Validate a plain mapping (as YAML gives it) into a :class:`Config`."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: the top level must be a mapping of sections, got {type(data).__name__}")
    try:
        cfg = Config.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_error(err, source)) from None
    design = data.get("design")
    cfg._schedule_given = isinstance(design, dict) and design.get("weight_schedule") is not None
    return cfg


def load_config(path: str | Path) -> Config:
    """Read and validate a YAML config file.

    Raises
    ------
    ConfigError
        The file is missing, not YAML, or does not validate (the message names the key).
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"{path}: cannot read the config file ({err})") from None
    data = load_yaml_text(text, str(path))
    if data is None:
        raise ConfigError(f"{path}: the config file is empty; expected sections such as 'model' and 'horizon'")
    cfg = config_from_dict(data, source=str(path))
    cfg._base_dir = path.resolve().parent
    return cfg


def resolve_matrix(spec: Any, n: int, key: str, *, definite: Literal["pd", "psd"] = "psd") -> np.ndarray:
    """Turn a scalar / diagonal list / full matrix spec into an ``(n, n)`` array.

    Only for small ``n`` (inputs, outputs, ROM order); the state-sized initial covariance is
    never formed as a matrix (see :func:`resolve_diagonal`).
    """
    try:
        arr = np.asarray(spec, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"{key}: expected a scalar, a list of {n} or a {n}x{n} matrix with rows of equal length") from None
    if arr.ndim == 0:
        mat = float(arr) * np.eye(n)
    elif arr.ndim == 1:
        if arr.shape[0] != n:
            raise ConfigError(f"{key}: expected a scalar, a list of {n} diagonal entries or a {n}x{n} matrix, got a list of {arr.shape[0]}")
        mat = np.diag(arr)
    elif arr.ndim == 2 and arr.shape == (n, n):
        if not np.allclose(arr, arr.T, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(arr).max())):
            raise ConfigError(f"{key}: the matrix must be symmetric")
        mat = 0.5 * (arr + arr.T)
    else:
        raise ConfigError(f"{key}: expected a scalar, a list of {n} or a {n}x{n} matrix, got shape {arr.shape}")
    eig = np.linalg.eigvalsh(mat) if n else np.zeros(0)
    scale = max(1.0, float(np.abs(mat).max())) if n else 1.0
    if definite == "pd" and (eig <= 1e-12 * scale).any():
        raise ConfigError(f"{key}: must be positive definite (smallest eigenvalue {eig.min():.3g})")
    if definite == "psd" and (eig < -1e-12 * scale).any():
        raise ConfigError(f"{key}: must be positive semi-definite (smallest eigenvalue {eig.min():.3g})")
    return mat


def resolve_diagonal(spec: Any, n: int, key: str) -> np.ndarray:
    """A state-sized covariance as its diagonal ``(n,)``: scalar or list only (no n x n matrix)."""
    try:
        arr = np.asarray(spec, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"{key}: expected a scalar or a list of {n} variances") from None
    if arr.ndim == 0:
        diag = np.full(n, float(arr))
    elif arr.ndim == 1 and arr.shape[0] == n:
        diag = arr.copy()
    else:
        raise ConfigError(f"{key}: expected a scalar or a list of {n} variances (one per state), got shape {arr.shape}")
    if (diag < 0).any():
        raise ConfigError(f"{key}: variances must be non-negative, got min {diag.min():.3g}")
    return diag
