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

from dataclasses import dataclass
from typing import Any, Callable, Mapping, Protocol

import numpy as np

from ..cost import bound_arrays
from ..simulation.linearize import jacobians
from .lqg import kalman_gains, kalman_step, lqr_gains, rows_times

__all__ = ["Controller", "OpenLoop", "LQGController", "ControllerInputs", "ControllerSpec", "CONTROLLERS"]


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


class LQGController:
    """``du_k = -L_k da_hat_k`` with the Kalman update of DESIGN.md (eq. (k_1)).

    Parameters
    ----------
    A : (N, r, r); B : (N, r, n_u); C : (N+1, n_y, r); L : (N, n_u, r); K : (N+1, r, n_y)
    """

    def __init__(self, A: np.ndarray, B: np.ndarray, C: np.ndarray, L: np.ndarray, K: np.ndarray) -> None:
        self.A, self.B, self.C, self.L, self.K = A, B, C, L, K
        self.da_hat = np.zeros((0, A.shape[1]))

    def reset(self, runs: int) -> None:
        self.da_hat = np.zeros((runs, self.A.shape[1]))

    def control(self, k: int) -> np.ndarray:
        return -rows_times(self.da_hat, self.L[k])   # batch-size-invariant bits (lqg.rows_times)

    def update(self, k: int, du: np.ndarray, dy_next: np.ndarray) -> None:
        self.da_hat = kalman_step(self.da_hat, du, dy_next, self.A[k], self.B[k], self.C[k + 1], self.K[k + 1])


@dataclass(frozen=True)
class ControllerInputs:
    """What a controller may be built from.

    Attributes
    ----------
    model : the black box (``step``, ``observe``, ``n_x``, ``n_u``, ``n_y``)
    x_nom : (N+1, n_x); u_nom : (N, n_u); y_nom : (N+1, n_y) the noise-free nominal
    rom : ``A (N, r, r)``, ``B (N, r, n_u)``, ``C (N+1, n_y, r)`` of the identified ROM
    gains : ``L (N, n_u, r)``, ``K (N+1, r, n_y)`` designed on it
    state_weights : (N+1,) ``w_k`` of the task's state term ``w_k mean_i dx_i^2``
    R : (n_u, n_u) control weight; W : (n_u, n_u), V : (n_y, n_y) noise covariances
    initial_var : (n_x,) variances of the initial state
    bounds : ``(lower, upper)`` of the applied command, each (n_u,) or None, when the actuators
        saturate (``evaluate.saturate``); None when every command is applied as it is
    cost : the task cost (``TaskCost``), for controllers that re-plan against it
    settings : the controllers' options (the config's ``evaluate`` section: ``mpc``, ``replan``)
    progress : ``(done, total, phase)`` callback for a long build (``phase`` names the part
        under way, e.g. the oracle's "LQR backward pass"), or None
    spread : the model for a build's own lockstep rollouts (the oracle's linearization), its
        ``step`` calls split by rows over the stage's executor (``Executor.spread()``); None:
        ``model``. Only a build uses it: a controller that steps the black box during the runs
        keeps ``model`` (it is shipped to the workers by ``with_model``)
    """

    model: Any
    x_nom: np.ndarray
    u_nom: np.ndarray
    y_nom: np.ndarray
    rom: Mapping[str, np.ndarray]
    gains: Mapping[str, np.ndarray]
    state_weights: np.ndarray
    R: np.ndarray
    W: np.ndarray
    V: np.ndarray
    initial_var: np.ndarray
    bounds: tuple[np.ndarray | None, np.ndarray | None] | None = None
    cost: Any = None
    settings: Any = None
    progress: Callable[[int, int, str], None] | None = None
    spread: Any = None

    def deviation_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounds on ``du_k``: the actuator bounds minus the nominal, ``(N, n_u)`` each (+-inf where
        there is none, or when the actuators do not saturate)."""
        lower, upper = bound_arrays(self.bounds, self.u_nom.shape[1])
        return lower - self.u_nom, upper - self.u_nom


def _rom_lqg(inp: ControllerInputs) -> tuple[Controller, int]:
    r = inp.rom
    return LQGController(r["A"], r["B"], r["C"], inp.gains["L"], inp.gains["K"]), 0


def _open_loop(inp: ControllerInputs) -> tuple[Controller, int]:
    return OpenLoop(inp.u_nom.shape[1]), 0


def _oracle(inp: ControllerInputs) -> tuple[Controller, int]:
    """Full-order LQG on the central-difference linearization along the nominal.

    Costs ``2 (n_x + n_u)`` rollout-steps per time step (O(n_x) rollouts per step) and
    ``n_x x n_x`` matrices at every step: for small ``n_x`` only. It holds the Jacobians
    ``A (N, n_x, n_x)`` (the LQR's backward pass, the filter's forward pass and every run's
    filter step need them: :func:`oracle_bytes`) and the gains; the weights ``w_k I / n_x`` and
    the Riccati matrices ``S``, ``P`` exist one step at a time. Progress: the linearization's
    ``N + 1`` steps, then the two passes' ``N`` each (:func:`oracle_progress_total`).
    """
    N = inp.u_nom.shape[0]
    total = oracle_progress_total(N)

    def phase(offset: int, text: str):
        if inp.progress is None:
            return None
        return lambda done: inp.progress(offset + done, total, text)

    model = inp.model if inp.spread is None else inp.spread
    A, B, C, steps = jacobians(model, inp.x_nom, inp.u_nom, progress=phase(0, "linearization"))
    n_x = inp.x_nom.shape[1]
    eye = np.eye(n_x)
    w = inp.state_weights
    # The task's own state weight on the whole state: w_k mean_i dx_i^2 = dx' (w_k / n_x) I dx,
    # formed per step (the same bits as the (N, n_x, n_x) array w[:, None, None] * eye / n_x).
    L, _ = lqr_gains(A, B, lambda k: w[k] * eye / n_x, inp.R, w[-1] * eye / n_x, keep=False,
                     progress=phase(N + 1, "LQR backward pass"))
    K, _ = kalman_gains(A, B, C, inp.W, inp.V, np.diag(inp.initial_var), keep=False,
                        progress=phase(2 * N + 1, "Kalman forward pass"))
    return LQGController(A, B, C, L, K), steps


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


def _rom_state_weights(inp: ControllerInputs) -> np.ndarray:
    """The design's ROM state weights ``Q (N+1, r, r)``: gains.h5's ``Q``, or, for a gains.h5
    without it, recovered from the Riccati recursion ``Q_k = S_k - A_k' S_{k+1} (A_k - B_k L_k)``."""
    g, r = inp.gains, inp.rom
    if "Q" in g:
        return g["Q"]
    A, B, S, L = r["A"], r["B"], g["S"], g["L"]
    Q = np.empty_like(S)
    Q[-1] = S[-1]
    Q[:-1] = S[:-1] - np.swapaxes(A, 1, 2) @ S[1:] @ (A - B @ L)
    return 0.5 * (Q + np.swapaxes(Q, 1, 2))


def _mpc(inp: ControllerInputs) -> tuple[Controller, int]:
    """Receding-horizon constrained LQ on the ROM, batched over runs (mpc.py)."""
    from .mpc import MPCController

    opts = inp.settings.mpc
    r, g = inp.rom, inp.gains
    lower, upper = inp.deviation_bounds()
    return MPCController(r["A"], r["B"], r["C"], g["K"], _rom_state_weights(inp), inp.R, g["S"], lower, upper,
                         horizon=opts.horizon, max_iter=opts.max_iter, tol=opts.tol), 0


def _summarize_mpc(totals: dict, runs: int) -> dict:
    from .mpc import summarize

    return summarize(totals, runs)


def _summarize_replan(totals: dict, runs: int) -> dict:
    from .replan import summarize

    return summarize(totals, runs)


def _replan(inp: ControllerInputs) -> tuple[Controller, int]:
    """ROM-LQG that re-solves a run's open-loop problem when its trigger fires (replan.py)."""
    from .replan import ReplanController

    opts = inp.settings.replan
    r, g = inp.rom, inp.gains
    return ReplanController(
        inp.model, inp.x_nom, inp.u_nom, inp.y_nom, r["A"], r["B"], r["C"], r["C_z"], r["pod_basis"],
        g["L"], g["K"], g["S"], g["P"], inp.W, inp.V, inp.cost, inp.bounds, trigger=opts.trigger,
        threshold=opts.threshold, max_replans=opts.max_replans, min_gap=opts.min_gap, block=opts.block,
        iterations=opts.iterations,
    ), 0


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
    build_total: Callable[[int], int] = lambda N: N + 1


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
                             summarize=_summarize_replan),
}
