"""What a report shows, read back from a run directory: :class:`Run` and :func:`load_run`.

Labels and units come from the model through evaluation.h5's root attributes; each is optional,
so an evaluation.h5 written before an attribute existed still renders:

=====================  ==========================================  =====================================
attribute              meaning                                     when missing (or unreadable)
=====================  ==========================================  =====================================
``state_name``         what the state is ("temperature")           ``"state"``
``state_unit``         its unit ("°F")                             no unit
``input_name``         what the inputs are ("heater input")        ``"input"``
``coords_unit``        unit of ``coords`` ("m")                    ``"index"``: positions are indices
``model_label``        the model's name                            ``"model"``
``input_names``        JSON list, one name per input               ``u0, u1, ...``
``output_names``       JSON list, one name per output              ``y0, y1, ...``
``controllers``        JSON list, the order controllers are shown  the groups in file order
``controller_labels``  JSON dict name -> human label               the name itself
``grid_shape``         JSON list of ints, how a state reshapes     none (``[]``)
``cost_resolved``      JSON dict, the cost in force (bounds)       no bounds drawn
=====================  ==========================================  =====================================

``coords`` is ``(n_x,)`` for a 1-D model or ``(n_x, d)``; with ``d = 2`` the report draws field
maps: with a two-entry ``grid_shape`` ``(rows, cols)`` a state vector reshapes in C order
(``i = row * cols + col``, rows along y, columns along x), without one the nodes are scattered
and the maps are drawn on their triangulation. A gridded model without
positions (``coords_unit`` "index", ``coords`` the state indices) is placed at its grid indices.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ..artifacts import Artifact, read_artifact
from ..rundir import published
from ..errors import ArtifactError
from ..facts import BY_KIND, STAGES
from ..numerics.control.controllers import CONTROLLERS
from ..yamlio import load_yaml_text

__all__ = ["Run", "load_run", "build_run", "finite_or_none", "CLOSED_LOOP", "OPEN_LOOP", "ORACLE"]

# Controllers the report's prose discusses by role (the paper's method, its baseline and its
# reference). Every other name is tabulated, coloured and drawn like these, just not discussed.
# The figures that follow "the" feedback controller take the first listed one whose registry
# entry has feedback (a name the registry does not know counts as feedback).
CLOSED_LOOP, OPEN_LOOP, ORACLE = "closed_loop", "open_loop", "oracle"
LAZY_BYTES = 64 * 2**20


def _has_feedback(name: str) -> bool:
    spec = CONTROLLERS.get(name)
    return spec is None or spec.feedback


def finite_or_none(value: Any) -> float | None:
    """``value`` as a finite float, or None (missing, NaN, not a number)."""
    try:
        value = float(value)
    except (TypeError, ValueError):
        return None
    return value if math.isfinite(value) else None


def _json(value: Any) -> Any:
    try:
        return json.loads(value) if isinstance(value, str) else value
    except ValueError:
        return None


def _json_list(value: Any) -> list[str] | None:
    out = _json(value)
    return [str(v) for v in out] if isinstance(out, list) else None


def _names(value: Any, n: int, stem: str) -> list[str]:
    names = _json_list(value)
    return names if names is not None and len(names) == n else [f"{stem}{i}" for i in range(n)]


def _grid_shape(value: Any) -> tuple[int, ...]:
    out = _json(value)
    try:
        return tuple(int(v) for v in out) if isinstance(out, list) else ()
    except (TypeError, ValueError):
        return ()




def _config_yaml(text: Any, path: Path) -> dict[str, Any]:
    """The resolved config an artifact carries (``config_yaml``), parsed within a config's limits."""
    if not isinstance(text, str):
        return {}
    try:
        config = load_yaml_text(text, f"{path}: config_yaml", ArtifactError)
    except ArtifactError as err:
        raise ArtifactError(f"{err}; it is not a config soc wrote: rerun `{BY_KIND['evaluation'].command}`") from None
    return config if isinstance(config, dict) else {}


def _text(value: Any, default: str) -> str:
    return value if isinstance(value, str) and value else default


@dataclass
class Run:
    """Everything a figure or the report needs, read from the run directory."""

    run_dir: Path
    artifacts: Mapping[str, Artifact]   # kind (nominal, rom, gains, evaluation) -> artifact
    summary: dict[str, Any]
    config: dict[str, Any]
    controllers: list[str]         # shown: groups of evaluation.h5 that summary.json has metrics for
    listed: list[str]              # the ``controllers`` attribute (fixes each one's colour)
    labels: dict[str, str]         # controller name -> human label
    time: np.ndarray               # (N+1,) [s]
    coords: np.ndarray             # (n_x,) or (n_x, d)
    coords_unit: str | None        # None: coords are state indices
    grid_shape: tuple[int, ...]    # () or one entry per grid axis: (rows, cols) on a plate
    target: np.ndarray             # (n_x,)
    band: float | None
    hold_start: float | None
    dt: float
    input_names: list[str]
    output_names: list[str]
    model_label: str
    runs: int
    state_name: str
    state_unit: str                # "" = no unit
    input_name: str
    u_lower: np.ndarray | None = None     # (n_u,) the task's control bounds (-inf / inf: none)
    u_upper: np.ndarray | None = None
    band_subject: str = "every state"     # what the band checks: the states the task weighs, or its outputs
    n_x: int = field(init=False)
    n_u: int = field(init=False)
    n_y: int = field(init=False)
    N: int = field(init=False)

    def __post_init__(self) -> None:
        u = np.asarray(self.nominal["u"])
        self.N, self.n_u = u.shape
        self.n_x = np.shape(self.nominal["x"])[1]
        self.n_y = np.shape(self.nominal["y"])[1]

    @property
    def nominal(self) -> Artifact:
        return self.artifacts["nominal"]

    @property
    def rom(self) -> Artifact:
        return self.artifacts["rom"]

    @property
    def gains(self) -> Artifact:
        return self.artifacts["gains"]

    @property
    def evaluation(self) -> Artifact:
        return self.artifacts["evaluation"]

    # -- controllers ----------------------------------------------------------------------------

    def group(self, name: str) -> dict[str, np.ndarray] | None:
        g = self.evaluation.data.get(name)
        return g if isinstance(g, dict) else None

    def label(self, name: str) -> str:
        return self.labels.get(name, name)

    def color(self, name: str) -> str:
        """Matplotlib's cycle by the order of the ``controllers`` attribute (stable across figures)."""
        return f"C{self.listed.index(name) % 10}"

    @property
    def feedback(self) -> str | None:
        """The first listed feedback controller, else the first controller, else None."""
        return next((c for c in self.controllers if _has_feedback(c)), self.controllers[0] if self.controllers else None)

    def snapshots(self, start: bool = False) -> list[int]:
        """Time steps to show a state at: the hold start (else mid-horizon) and the end, after
        ``k = 0`` when ``start``."""
        end = len(self.time) - 1
        mid = self.hold_start if self.hold_start is not None else float(self.time[end // 2])
        steps = ([0] if start else []) + [int(np.argmin(np.abs(self.time - mid))), end]
        return sorted(set(steps))

    # -- space ----------------------------------------------------------------------------------

    @property
    def dims(self) -> int:
        return 1 if self.coords.ndim == 1 else self.coords.shape[1]

    @property
    def is_field(self) -> bool:
        """A 2-D model: the report draws maps instead of profiles along a line (on its grid, or
        on a triangulation of scattered nodes)."""
        return self.dims == 2

    @property
    def is_grid(self) -> bool:
        """A 2-D model on a ``(rows, cols)`` grid (maps as images, not triangulations)."""
        return self.dims == 2 and len(self.grid_shape) == 2

    def axis_label(self, axis: str) -> str:
        """``axis`` is "x" or "y" (2-D) or "position" (1-D)."""
        if self.coords_unit is None:
            return {"x": "column index", "y": "row index"}.get(axis, "state index")
        return f"{axis} [{self.coords_unit}]"

    def position(self, i: int) -> str:
        """Where state ``i`` is, for titles and captions."""
        if self.coords_unit is None:
            return f"state {i}"
        c = self.coords[i]
        if self.dims == 1:
            return f"x = {float(c):.3g} {self.coords_unit}"
        names = ("x", "y", "z")[: self.dims] if self.dims <= 3 else [f"x{j}" for j in range(self.dims)]
        return f"({', '.join(names)}) = ({', '.join(f'{v:.3g}' for v in c)}) {self.coords_unit}"

    # -- the state's quantity ---------------------------------------------------------------------

    def value_label(self, prefix: str = "") -> str:
        text = f"{prefix}{self.state_name}"
        return f"{text} [{self.state_unit}]" if self.state_unit else text

    @property
    def error_label(self) -> str:
        if self.state_unit:
            return f"{self.state_name} error [{self.state_unit}]"
        return f"{self.state_name} error x - x_nominal"


def build_run(run_dir: Path, arts: dict[str, Artifact], summary: dict[str, Any]) -> Run:
    """A :class:`Run` from artifacts already read (``arts`` has nominal, rom, gains, evaluation).

    Raises
    ------
    ArtifactError
        evaluation.h5 lacks ``time``, ``coords`` or ``target``, or they or ``grid_shape`` disagree
        with nominal.h5.
    """
    ev = arts["evaluation"]
    a = ev.attrs
    rerun = f"rerun `{BY_KIND['evaluation'].command}`"
    if not isinstance(summary.get("controllers"), dict):
        raise ArtifactError(f"{run_dir / 'summary.json'}: has no 'controllers' mapping; {rerun}")
    config = _config_yaml(a.get("config_yaml", ""), ev.path)
    groups = [name for name, value in ev.data.items() if isinstance(value, dict)]
    listed = _json_list(a.get("controllers")) or groups
    controllers = [c for c in listed if c in groups and c in summary["controllers"]]
    for name in ("time", "coords", "target"):
        if name not in ev.data:
            raise ArtifactError(f"{ev.path}: dataset {name!r} is missing; {rerun}")
    n_x = np.shape(arts["nominal"]["x"])[1]
    n_u = np.shape(arts["nominal"]["u"])[1]
    n_y = np.shape(arts["nominal"]["y"])[1]
    coords = np.asarray(ev["coords"], float)
    if coords.ndim == 2 and coords.shape[1] == 1:
        coords = coords[:, 0]
    if coords.ndim not in (1, 2) or coords.shape[0] != n_x:
        raise ArtifactError(f"{ev.path}: dataset 'coords' has shape {coords.shape}, expected ({n_x},) or "
                            f"({n_x}, d); {rerun}")
    time = np.asarray(ev["time"], float)
    if time.shape != (np.shape(arts["nominal"]["x"])[0],):
        raise ArtifactError(f"{ev.path}: dataset 'time' has shape {time.shape}, expected "
                            f"({np.shape(arts['nominal']['x'])[0]},) as nominal.h5's x; {rerun}")
    grid = _grid_shape(a.get("grid_shape"))
    if grid and math.prod(grid) != n_x:
        raise ArtifactError(f"{ev.path}: attribute grid_shape {list(grid)} does not hold n_x = {n_x} states; {rerun}")
    unit = _text(a.get("coords_unit"), "index")
    if len(grid) > 1 and coords.ndim == 1 and unit == "index":
        # A gridded model without positions: its grid indices (x = column, ...), so it gets maps.
        coords = np.stack(np.unravel_index(np.arange(n_x), grid)[::-1], axis=1).astype(float)
    labels = _json(a.get("controller_labels"))
    labels = {str(k): str(v) for k, v in labels.items()} if isinstance(labels, dict) else {}
    # an older evaluation.h5 without labels: the registry's, for the controllers it knows
    labels = {**{c: CONTROLLERS[c].label for c in listed if c in CONTROLLERS}, **labels}
    band = finite_or_none(a.get("band"))
    u_lower, u_upper = _bounds(a.get("cost_resolved"), n_u)
    subject = band_subject(a.get("cost_resolved"), n_x)
    return Run(
        run_dir=run_dir, artifacts=dict(arts), summary=summary, config=config if isinstance(config, dict) else {},
        controllers=controllers, listed=listed, labels=labels, time=time, coords=coords,
        coords_unit=None if unit == "index" else unit, grid_shape=grid, target=np.asarray(ev["target"], float),
        band=band if band is not None and band > 0 else None, hold_start=finite_or_none(a.get("hold_start")),
        dt=float(a.get("dt", arts["nominal"].attrs.get("dt", 1.0))),
        input_names=_names(a.get("input_names"), n_u, "u"), output_names=_names(a.get("output_names"), n_y, "y"),
        model_label=_text(a.get("model_label"), "model"), runs=int(a.get("runs", summary.get("runs", 0))),
        state_name=_text(a.get("state_name"), "state"), state_unit=_text(a.get("state_unit"), ""),
        input_name=_text(a.get("input_name"), "input"), u_lower=u_lower, u_upper=u_upper,
        band_subject=subject,
    )


def band_subject(value: Any, n_x: int) -> str:
    """What the success band checks, in words, from the resolved cost (``cost_resolved`` JSON):
    the performance outputs when the task weighs them, else the states it weighs (all of them
    with a uniform weight, a region's, or those of a per-state weight above 0)
    (soc_cli/numerics/cost.py)."""
    cost = _json(value)
    if not isinstance(cost, dict):
        return "every state"
    if cost.get("performance_weight") is not None:
        return "every performance output"
    weight = cost.get("state_weight")
    if isinstance(weight, str):
        return f"every state of the region {weight!r}"
    if isinstance(weight, list):
        count = int(np.count_nonzero(np.asarray(weight, float) > 0))
        return "every state" if count == n_x else f"the {count} of {n_x} states the task weighs"
    return "every state"


def _bounds(value: Any, n_u: int) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The control bounds in the resolved cost (``cost_resolved`` JSON), each ``(n_u,)`` or None."""
    cost = _json(value)
    out = []
    for key in ("u_lower", "u_upper"):
        v = cost.get(key) if isinstance(cost, dict) else None
        try:
            arr = None if v is None else np.broadcast_to(np.asarray(v, float), (n_u,)).copy()
        except (TypeError, ValueError):
            arr = None
        out.append(arr)
    return out[0], out[1]


def check_chain(run_dir: Path, arts: Mapping[str, Artifact]) -> None:
    """Every artifact was made from the upstream files beside it (the hashes it recorded are
    those of the files read now), as the stages check: a report never mixes runs."""
    for s in STAGES:
        art = arts[s.kind]
        for name, sha in art.upstream.items():
            upstream = next((a for a in arts.values() if a.path.name == name), None)
            found = upstream.sha256 if upstream is not None and upstream.sha256 else None
            if found is not None and found != sha:
                raise ArtifactError(f"{art.path}: made from another {name} than the one in {run_dir}; rerun "
                                    f"`{s.command}` and what follows it (or `soc run`)")


def load_run(run_dir: Path) -> Run:
    """Read the four artifacts of ``run_dir``, check that each was made from the others, and take
    the summary evaluation.h5 carries (summary.json is its copy: the fallback for an
    evaluation.h5 without one).

    Raises
    ------
    ArtifactError
        A file is missing, corrupt, of the wrong kind, or made from another upstream file.
    """
    # State-sized datasets stay on disk (the figures read a few rows or columns of them).
    members = published(run_dir)
    arts = {s.kind: read_artifact(run_dir / s.filename, s.kind, lazy_bytes=LAZY_BYTES, published=members.get(s.filename))
            for s in STAGES}
    check_chain(run_dir, arts)
    path = run_dir / "summary.json"
    carried = arts["evaluation"].attrs.get("summary_json")
    if isinstance(carried, str):
        summary = json.loads(carried)
    elif path.is_file():
        try:
            summary = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise ArtifactError(f"{path}: not valid JSON ({err}); rerun `{BY_KIND['evaluation'].command}`") from None
    else:
        raise ArtifactError(f"{path}: not found; run `{BY_KIND['evaluation'].command}` first")
    return build_run(run_dir, arts, summary if isinstance(summary, dict) else {})
