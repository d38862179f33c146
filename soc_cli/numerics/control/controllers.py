"""Feedback controllers of the Monte Carlo (paper Algorithm 3) and their registry.

A controller acts on deviations from the nominal, for a batch of runs at once::

    reset(runs)                  before the first step
    control(k) -> du (R, n_u)    the feedback at step k (u_k = u_nominal_k + du)
    update(k, du, dy_next)       told the applied deviation du_k and dy_{k+1} = y_{k+1} - y_nominal_{k+1}

Every controller is one entry of :data:`CONTROLLERS`: a build function from
:class:`ControllerInputs` (the nominal, the ROM and its gains, the task's weights and noise) and
the facts the evaluate stage needs (its label, whether it forms full-order matrices). The
config's ``evaluate.controllers``, the preflight and the evaluate stage all read that table.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Callable, Mapping, Protocol

import numpy as np

from ..cost import bound_arrays
from ..linear import ROM, Gains, Nominal, NoiseModel
from ..simulation.linearize import jacobians, performance_jacobians
from ..batching import rows_times
from .lqg import InitialMeasurement, kalman_gains, kalman_step, lqr_gains
from .rate import rate_lqr_gains
from .weights import degenerate_terminal, design_state_weights, performance_weights, task_state_weight, with_floor

__all__ = ["Controller", "OpenLoop", "LQGController", "ControllerInputs", "ControllerSpec", "CONTROLLERS",
           "ROM_FEATURES"]


class Controller(Protocol):
    def reset(self, runs: int) -> None: ...

    def control(self, k: int) -> np.ndarray: ...

    def update(self, k: int, du: np.ndarray, dy_next: np.ndarray) -> None: ...


class OpenLoop:
    """The nominal control alone: ``du = 0``."""

    def __init__(self, n_u: int) -> None:
        self.n_u = n_u
        self.runs = 0

    def reset(self, runs: int) -> None:
        self.runs = runs

    def control(self, k: int) -> np.ndarray:
        return np.zeros((self.runs, self.n_u))

    def update(self, k: int, du: np.ndarray, dy_next: np.ndarray) -> None:
        pass


class LQGController(InitialMeasurement):
    """``du_k = -L_k da_hat_k`` with the Kalman update of docs/design.md (eq. (k_1)); with gains
    on the move applied last (the task's rate weight, :mod:`.rate`),
    ``du_k = -L_k da_hat_k - L_u,k du_{k-1}`` (``du_{-1} = 0``; ``du_{k-1}`` is the deviation
    :meth:`update` was told, the applied one).

    Parameters
    ----------
    A : (N, r, r); B : (N, r, n_u); C : (N+1, n_y, r); L : (N, n_u, r); K : (N+1, r, n_y);
    L_u : (N, n_u, n_u) or None
    """

    def __init__(self, A: np.ndarray, B: np.ndarray, C: np.ndarray, L: np.ndarray, K: np.ndarray,
                 L_u: np.ndarray | None = None) -> None:
        self.A, self.B, self.C, self.L, self.K, self.L_u = A, B, C, L, K, L_u
        self.da_hat = np.zeros((0, A.shape[1]))
        self.du_last = np.zeros((0, L.shape[1]))

    def reset(self, runs: int) -> None:
        self.da_hat = np.zeros((runs, self.A.shape[1]))
        self.du_last = np.zeros((runs, self.L.shape[1]))

    def control(self, k: int) -> np.ndarray:
        du = -rows_times(self.da_hat, self.L[k])   # batch-size-invariant bits (batching.rows_times)
        if self.L_u is not None:
            du = du - rows_times(self.du_last, self.L_u[k])
        return du

    def update(self, k: int, du: np.ndarray, dy_next: np.ndarray) -> None:
        self.da_hat = kalman_step(self.da_hat, du, dy_next, self.A[k], self.B[k], self.C[k + 1], self.K[k + 1])
        if self.L_u is not None:
            self.du_last = np.array(du, dtype=float)


@dataclass(frozen=True)
class ControllerInputs:
    """What a controller may be built from.

    Attributes
    ----------
    model : the black box (``step``, ``observe``, ``n_x``, ``n_u``, ``n_y``)
    nominal : Nominal, the noise-free nominal (with its states ``x``)
    rom : ROM, the identified ROM (its performance outputs where identified)
    gains : Gains, designed on it
    noise : NoiseModel, ``W``, ``V`` and the initial spread ``initial_var``
    cost : TaskCost, the task (its state weights ``w_k`` of ``w_k mean_i dx_i^2``, its target)
    R : (n_u, n_u) the design's control weight (resolved: the task's unless the config sets it)
    bounds : ``(lower, upper)`` of the applied command, each (n_u,) or None, when the actuators
        saturate (``evaluate.saturate``); None when every command is applied as it is
    settings : the controllers' options (the config's ``evaluate`` section: ``mpc``, ``replan``)
    progress : ``(done, total, phase)`` callback for a long build (``phase`` names the part
        under way, e.g. the oracle's "LQR backward pass"), or None
    spread : the model for a build's own lockstep rollouts (the oracle's linearization), its
        ``step`` calls split by rows over the stage's executor (``Executor.spread()``); None:
        ``model``. Only a build uses it: a controller that steps the black box during the runs
        keeps ``model`` (it is shipped to the workers by ``with_model``)
    """

    model: Any
    nominal: Nominal
    rom: ROM
    gains: Gains
    noise: NoiseModel
    cost: Any
    R: np.ndarray
    bounds: tuple[np.ndarray | None, np.ndarray | None] | None = None
    settings: Any = None
    progress: Callable[[int, int, str], None] | None = None
    spread: Any = None

    def deviation_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounds on ``du_k``: the actuator bounds minus the nominal, ``(N, n_u)`` each (+-inf where
        there is none, or when the actuators do not saturate)."""
        u_nom = self.nominal.u
        lower, upper = bound_arrays(self.bounds, u_nom.shape[1])
        return lower - u_nom, upper - u_nom


def _rom_lqg(inp: ControllerInputs) -> tuple[Controller, int]:
    r = inp.rom
    return LQGController(r.A, r.B, r.C, inp.gains.L, inp.gains.K, inp.gains.L_u), 0


def _open_loop(inp: ControllerInputs) -> tuple[Controller, int]:
    return OpenLoop(inp.nominal.n_u), 0


def _oracle(inp: ControllerInputs) -> tuple[Controller, int]:
    """Full-order LQG on the central-difference linearization along the nominal.

    Costs ``2 (n_x + n_u)`` rollout-steps per time step (O(n_x) rollouts per step) and
    ``n_x x n_x`` matrices at every step: for small ``n_x`` only. It holds the Jacobians
    ``A (N, n_x, n_x)`` (the LQR's backward pass, the filter's forward pass and every run's
    filter step need them: :func:`oracle_bytes`) and the gains; the weights ``w_k I / n_x`` and
    the Riccati matrices ``S``, ``P`` exist one step at a time. Progress: the linearization's
    ``N + 1`` steps, then the two passes' ``N`` each (:func:`oracle_progress_total`).
    """
    x_nom, u_nom = inp.nominal.states, inp.nominal.u
    N = u_nom.shape[0]
    total = oracle_progress_total(N)

    def phase(offset: int, text: str):
        if inp.progress is None:
            return None
        return lambda done: inp.progress(offset + done, total, text)

    model = inp.model if inp.spread is None else inp.spread
    # the disturbance's own full-order channels B_w (finite differences in w) where it has them
    n_w = inp.noise.n_u if inp.noise.disturbance else 0
    if n_w:
        A, B, G, C, steps = jacobians(model, x_nom, u_nom, progress=phase(0, "linearization"), n_w=n_w)
    else:
        A, B, C, steps = jacobians(model, x_nom, u_nom, progress=phase(0, "linearization"))
        G = B
    n_x = x_nom.shape[1]
    cost = inp.cost
    eye = np.eye(n_x) if cost.state_weight is None else np.diag(cost.state_weight)
    # The task's own state weight on the whole state: w_k mean_i q_i dx_i^2 = dx' (w_k / n_x) diag(q) dx,
    # formed per step (the same bits as the (N, n_x, n_x) array q[:, None, None] * eye).
    q = task_state_weight(cost.weights, n_x)
    Q_at, Q_N, R, M = (lambda k: q[k] * eye), q[-1] * eye, inp.R, None
    if cost.performance is not None:
        # the task's performance outputs, linearized: the LQ standard form's Q, R and cross term
        C1, D12 = performance_jacobians(model, x_nom, u_nom)
        Qp, R, M = performance_weights(np.concatenate([q[:-1, None, None] * eye, Q_N[None]]), inp.R, C1, D12,
                                       cost.performance.weight, cost.w)
        Q_at = Qp[:-1]
    # a degenerate task (unstable modes no weight sees) or a singular R: as the design does (weights.py)
    Q_N, R, note, floor = degenerate_terminal(A, B, Q_at(N - 1) if callable(Q_at) else Q_at[-1], R, M, Q_N)
    L_u = None
    if cost.rate_weight is None:
        def solve(eps: float):
            Q_k = Q_at if not eps else (lambda k: Q_at(k) + eps * np.eye(n_x)) if callable(Q_at) else Q_at + eps * np.eye(n_x)
            return lqr_gains(A, B, Q_k, R, Q_N, M, keep=False, progress=phase(N + 1, "LQR backward pass"))

        (L, _), _ = with_floor(solve, floor, note)
    else:   # the task's rate weight: the full state augmented with the move applied last (rate.py)
        L, L_u, _, _ = rate_lqr_gains(A, B, Q_at, R, Q_N, M, cost.rate_weight, keep=False,
                                      progress=phase(N + 1, "LQR backward pass"))
    K, _ = kalman_gains(A, G, C, inp.noise.W, inp.noise.V, inp.noise.initial_cov, keep=False,
                        progress=phase(2 * N + 1, "Kalman forward pass"),
                        measure_first=bool(np.any(inp.gains.K[0])))   # y_0 where the design takes it
    return LQGController(A, B, C, L, K, L_u), steps


def oracle_progress_total(N: int) -> int:
    """Progress units of the oracle's build: linearization ``N + 1``, LQR ``N``, Kalman ``N``."""
    return 3 * N + 1


def oracle_bytes(N: int, n_x: int, n_u: int, n_y: int) -> int:
    """Peak bytes the oracle holds (exact for its arrays; Python integers, no overflow).

    Kept: the Jacobians ``A (N, n_x, n_x)``, ``B (N, n_x, n_u)``, ``C (N+1, n_y, n_x)`` and the
    gains ``L (N, n_u, n_x)``, ``K (N+1, n_x, n_y)``. Transient: the linearization's perturbed
    batch and its image (``(2 (n_x + n_u)) x n_x`` each, three copies), and the passes' ``n_x x n_x``
    temporaries (``S``, ``P``, their products, the weight and the PSD check: about 8).
    """
    kept = N * n_x * n_x + N * n_x * n_u + (N + 1) * n_y * n_x + N * n_u * n_x + (N + 1) * n_x * n_y
    transient = max(3 * 2 * (n_x + n_u) * n_x, 8 * n_x * n_x)
    return 8 * (kept + transient)


def oracle_flops(N: int, n_x: int, runs: int) -> int:
    """Floating-point operations of the oracle's Riccati passes and its filter in the runs:
    four ``n_x^3`` products per step (``A' S A``, ``A P A'``: 2 n_x^3 flops each), two
    Cholesky checks (``n_x^3 / 3`` each), and per run and step ``A_k dx`` (``2 n_x^2``)."""
    return N * (8 * n_x ** 3 + (2 * n_x ** 3) // 3) + 2 * runs * N * n_x * n_x


def _mpc(inp: ControllerInputs) -> tuple[Controller, int]:
    """Receding-horizon constrained LQ on the ROM, batched over runs (mpc.py)."""
    from .mpc import MPCController

    opts = inp.settings.mpc
    gains = replace(inp.gains, Q=design_state_weights(inp.rom, inp.gains))
    cost, rom = inp.cost, inp.rom
    # the design's own weights: per-step R and the cross term M where the task weighs performance
    # outputs with a direct term (gains.h5's R, M), the rate weight through the move applied last
    R = gains.R if gains.R is not None else inp.R
    if cost.rate_limit is not None:
        # the rate limit as boxes on the moves' changes (mpc.RateLimitMPC): the moves have no bounds
        # of their own and the outputs none (evaluate's check refuses the other cases)
        from .mpc import RateLimitMPC

        u_nom = inp.nominal.u
        return RateLimitMPC(rom, gains, R, opts.horizon, opts.max_iter, opts.tol, cost.rate_limit,
                            np.diff(u_nom, axis=0, prepend=u_nom[:1])), 0
    if cost.performance is not None and cost.performance.bounded:
        from .mpc import OutputBounds, OutputMPC, prediction_std

        x_nom, u_nom = inp.nominal.states, inp.nominal.u
        N = u_nom.shape[0]
        outputs = OutputBounds(
            C_z=rom.C_z, D_z=rom.D_z, z_nominal=inp.model.performance(x_nom[:N], u_nom),
            lower=cost.performance.lower, upper=cost.performance.upper,
            active=np.array([cost.bounds_apply(k) for k in range(N)]), penalty=_output_penalty(rom, gains, R),
            margin=None if not opts.output_margin else
            opts.output_margin * prediction_std(rom, inp.gains, inp.noise.W, rom.C_z),
        )
        return OutputMPC(rom, gains, R, inp.deviation_bounds(), opts.horizon, opts.max_iter, opts.tol,
                         outputs), 0
    return MPCController(inp.rom, gains, R, inp.deviation_bounds(), horizon=opts.horizon,
                         max_iter=opts.max_iter, tol=opts.tol), 0


def _output_penalty(rom: ROM, gains: Gains, R: np.ndarray) -> float:
    """The exact penalty's weight on an output bound's violation: 10^4 times the scale of the
    QP's curvature (the LQR's cost-to-go and ``R``), far above any multiplier a feasible bound
    needs, so the bounds hold wherever the moves can hold them."""
    return 1e4 * max(float(np.max(np.abs(gains.S))), float(np.max(np.abs(R))), 1.0)


def _summarize_mpc(totals: dict, runs: int) -> dict:
    from .mpc import summarize

    return summarize(totals, runs)


def _summarize_replan(totals: dict, runs: int) -> dict:
    from .replan import summarize

    return summarize(totals, runs)


def _replan(inp: ControllerInputs) -> tuple[Controller, int]:
    """ROM-LQG that re-solves a run's open-loop problem when its trigger fires (replan.py)."""
    from .replan import ReplanController, ReplanOptions

    opts = inp.settings.replan
    options = ReplanOptions(trigger=opts.trigger, threshold=opts.threshold, max_replans=opts.max_replans,
                            min_gap=opts.min_gap, block=opts.block, iterations=opts.iterations)
    return ReplanController(inp.model, inp.nominal, inp.rom, inp.gains, inp.noise, inp.cost, inp.bounds,
                            options), 0


# What a ROM may offer beyond A, B, C (ControllerSpec.needs): its performance outputs C_z and
# their POD basis (ROM.has_performance_outputs).
ROM_FEATURES = ("performance_outputs",)


@dataclass(frozen=True)
class ControllerSpec:
    """One controller of the Monte Carlo.

    Attributes
    ----------
    build : ``ControllerInputs -> (Controller, model_steps spent building it)``
    label : how figures and the report name it
    summary : one line for the docs
    full_order : forms ``n_x x n_x`` matrices (the stage refuses it above a state limit)
    feedback : acts on the measurements (False for the open loop; the report's figures of
        "the" closed loop follow the first listed controller with feedback)
    build_task : name of its build phase in progress output and timings, when the build is
        real work (the oracle's linearization); None when it is instant
    summarize : ``(totals, runs) -> fields`` for summary.json, from the totals its controller's
        optional ``report()`` gives (additive over runs; ``*_max`` keys by maximum); None: the
        totals as they are
    needs : what it needs from the ROM beyond ``A, B, C`` and the gains, each with why:
        ``{"performance_outputs": "replans from an estimate of the whole field"}`` (the evaluate
        stage refuses a config that does not identify them, naming the key that does)
    build_total : ``N -> `` the progress units of its build (``ControllerInputs.progress`` is
        called ``(done, total, phase)``), when it has a ``build_task``
    """

    build: Callable[[ControllerInputs], tuple[Controller, int]]
    label: str
    summary: str
    full_order: bool = False
    build_task: str | None = None
    feedback: bool = True
    summarize: Callable[[dict, int], dict] | None = None
    needs: Mapping[str, str] = field(default_factory=dict)

    build_total: Callable[[int], int] = lambda N: N + 1

    def __post_init__(self) -> None:
        unknown = set(self.needs) - set(ROM_FEATURES)
        if unknown:
            raise ValueError(f"ControllerSpec: needs {sorted(unknown)}; a ROM offers {sorted(ROM_FEATURES)}")


CONTROLLERS: dict[str, ControllerSpec] = {
    "closed_loop": ControllerSpec(_rom_lqg, "ROM-LQG (closed loop)",
                                  "LQG on the identified ROM (the paper's Algorithm 3)"),
    "open_loop": ControllerSpec(_open_loop, "open loop", "the nominal control alone", feedback=False),
    "oracle": ControllerSpec(_oracle, "full-order LQG (oracle)",
                             "full-order LQG on the exact linearization along the nominal",
                             full_order=True, build_task="oracle_linearization",
                             build_total=oracle_progress_total),
    "mpc": ControllerSpec(_mpc, "MPC on the ROM",
                          "receding-horizon constrained LQ on the ROM from its Kalman estimate (the actuator "
                          "bounds on nominal + du), batched over runs", summarize=_summarize_mpc),
    "replan": ControllerSpec(_replan, "ROM-LQG with replanning",
                             "ROM-LQG that re-solves a run's open-loop problem from its field estimate when "
                             "its trigger fires (needs identify.performance_outputs)",
                             summarize=_summarize_replan,
                             needs={"performance_outputs": "replans from an estimate of the whole field"}),
}
