"""Event-triggered replanning around the ROM-LQG (the method paper's Discussion; T-LQR).

Each run carries its own nominal. It starts as the shared one; when the run's trigger fires at
step ``t`` the open-loop problem is solved again from the run's current estimate of the field
over the rest of the horizon, and the run's LQG then tracks the new plan:

* **estimate of the field**: ``x_hat_t = x_plan_t + U (C_z,t da_hat_t)``, with ``U`` the POD
  basis and ``C_z`` the ROM's performance outputs (``identify.performance_outputs``): the ROM
  alone has no coordinates on the field. The run's own plan is kept as its POD coefficients
  ``z_plan_t = U' (x_plan_t - x_nominal_t)``, so no run stores an ``n_x``-sized trajectory.
* **trigger** (``evaluate.replan.trigger``): ``cost``, the expected extra cost of the estimated
  deviation ``da_hat' S_t da_hat`` (the LQR's cost-to-go) relative to the plan's remaining cost,
  above ``threshold``; or ``innovation``, the normalized innovations ``nu' S_y^{-1} nu`` of the
  last ``min_gap`` steps, a chi-square variable of ``n_y min_gap`` degrees of freedom on the
  model the filter assumes, with a tail probability below ``threshold``. At most
  ``max_replans`` per run, ``min_gap`` steps apart, and none in the last ``min_gap`` steps.
* **re-solve**: Gauss-Newton on the task cost of the remaining horizon, the plan's controls
  piecewise constant over blocks of ``block`` steps, warm-started from the run's current plan.
  The residuals are exact (rollouts of the black box from ``x_hat_t``); their Jacobian is the
  ROM's (``C_z Phi B``, shared by every run replanning at ``t``, so one Cholesky factor serves
  all of them); a step is kept only where it lowers the run's true cost (halved up to twice
  otherwise), and the plan stays within the actuator bounds (projected). A run none of whose
  steps lowered its cost stops iterating: its next step would be the same one, failing again.
* **afterwards** the run's filter restarts at ``da_hat = 0`` about its new plan and the ROM's
  gains are reused (the ROM is not identified again around the new plan).
* **the task** (:class:`~soc_cli.numerics.cost.TaskCost`): the re-solve, its line search and the
  cost trigger's scale charge the task's own terms: a per-state weight or region ``q`` (through
  ``G_q = U' diag(q) U`` in the Gauss-Newton matrix, ``U' (q * (x - target))`` in the gradient),
  the control matrix and reference, and the rate weight (the first move's change from the
  command applied last). With the design's gains on the move applied last (the rate weight,
  ``Gains.L_u``) the run's feedback is ``-L_k da_hat_k - L_u,k du_{k-1}``, ``du_{k-1}`` the last
  move's deviation from the run's own plan. A task on the model's performance outputs cannot
  reach here: replanning needs POD outputs, which identify does not combine with them yet.

All runs that fire at the same step are replanned in one batch of rollouts; every per-run
product goes through :func:`~soc_cli.numerics.batching.rows_times`, so a run's bits do not depend on
the batch it is simulated in.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass

import numpy as np
from scipy.linalg import cho_factor, cho_solve

from .. import validation as check
from ..cost import bound_arrays
from ..linear import ROM, Gains, Nominal, NoiseModel
from ..batching import rows_times, rows_times_at
from .lqg import InitialMeasurement, kalman_step
from .weights import pod_state_weight, task_state_weight

__all__ = ["ReplanController", "ReplanOptions", "summarize"]


def summarize(totals: dict, runs: int) -> dict:
    """summary.json's fields of the replan controller from :meth:`ReplanController.report`'s totals."""
    return {"replans_mean": totals.get("replans", 0) / max(runs, 1),
            "replan_seconds": float(totals.get("replan_seconds", 0.0)),
            "replan_model_steps": int(totals.get("replan_model_steps", 0))}


@dataclass(frozen=True)
class ReplanOptions:
    """When and how a :class:`ReplanController` replans (the config's ``evaluate.replan``).

    Attributes
    ----------
    trigger : ``"cost"`` or ``"innovation"``
    threshold : float
        ``cost``: the estimated extra cost relative to the plan's remaining cost; ``innovation``:
        the chi-square tail probability.
    max_replans, min_gap : int
        Replans per run at most, and steps between two of a run's (none in the last ``min_gap``).
    block : int
        Steps per piecewise-constant control block of a replan.
    iterations : int
        Gauss-Newton steps per replan.
    """

    trigger: str = "cost"
    threshold: float = 0.02
    max_replans: int = 3
    min_gap: int = 10
    block: int = 5
    iterations: int = 3

    def __post_init__(self) -> None:
        if self.trigger not in ("cost", "innovation"):
            raise ValueError(f"ReplanOptions: trigger must be 'cost' or 'innovation', found {self.trigger!r}")
        for name in ("min_gap", "block", "iterations"):
            check.positive_int("ReplanOptions", name, getattr(self, name))


class ReplanController(InitialMeasurement):
    """ROM-LQG whose nominal is re-solved per run when a trigger fires.

    Parameters
    ----------
    model : the black box (``step``, ``observe``)
    nominal : Nominal, the shared nominal (with its states ``x (N+1, n_x)``)
    rom : ROM, with its performance outputs ``C_z (N+1, r_z, r)`` and the orthonormal POD basis
        ``U (n_x, r_z)`` behind them
    gains : Gains, with the LQR cost-to-go ``S`` and the filter's covariances ``P``
    noise : NoiseModel, ``W (n_u, n_u)`` and ``V (n_y, n_y)`` (for the innovation test)
    cost : TaskCost (target, weights, control_weight)
    bounds : ``(lower, upper)`` of the command, each (n_u,) or None
    options : ReplanOptions
    """

    def __init__(self, model, nominal: Nominal, rom: ROM, gains: Gains, noise: NoiseModel, cost, bounds,
                 options: ReplanOptions = ReplanOptions()) -> None:
        name = "ReplanController"
        if rom.C_z is None or rom.pod_basis is None:
            raise ValueError(f"{name}: needs a ROM with performance outputs C_z and their POD basis")
        gains.check_fits(rom, name)
        gains.require(name, "S", "P")
        x_nom, u_nom, y_nom = nominal.states, nominal.u, nominal.y
        A, B, C, P, W, V = rom.A, rom.B, rom.C, gains.P, noise.W, noise.V
        self.model = model
        self.x_nom, self.u_nom, self.y_nom = x_nom, u_nom, y_nom
        self.A, self.B, self.C, self.C_z, self.U = A, B, C, rom.C_z, rom.pod_basis
        self.L, self.K, self.S = gains.L, gains.K, gains.S
        self.L_u = gains.L_u
        self.cost = cost
        if cost.performance is not None and cost.performance.weighted:
            raise ValueError(f"{name}: does not weigh the model's performance outputs (it needs POD outputs)")
        # the general task (a per-state weight, a control matrix or reference, a rate weight): its
        # own terms everywhere below; None: the uniform task, on the paper's expressions
        general = (cost.state_weight is not None or cost.control_matrix is not None
                   or cost.control_reference is not None or cost.rate_weight is not None)
        self.task = _Task.of(cost, rom.pod_basis, u_nom.shape[1]) if general else None
        self.lower, self.upper = bound_arrays(bounds, u_nom.shape[1])
        self.trigger, self.threshold = options.trigger, float(options.threshold)
        self.max_replans, self.min_gap = int(options.max_replans), int(options.min_gap)
        self.block, self.iterations = int(options.block), int(options.iterations)
        N = u_nom.shape[0]
        self.N = N
        # The innovation covariance the filter assumes at each step: C P_minus C' + V.
        S_y = np.zeros((N + 1, C.shape[1], C.shape[1]))
        for k in range(N):
            G = rom.noise_input[k]           # B_w where the model has disturbance channels
            P_minus = A[k] @ P[k] @ A[k].T + G @ W @ G.T
            S_y[k + 1] = C[k + 1] @ P_minus @ C[k + 1].T + V
        self.S_y_inv = np.linalg.inv(S_y[1:])
        # Remaining task cost of the shared nominal from step t on (the cost trigger's scale).
        if self.task is None:
            state = cost.weights[1:] * np.mean((x_nom[1:] - cost.target) ** 2, axis=1)
            control = cost.control_weight * np.sum(u_nom ** 2, axis=1)
            per_step = state + control
        else:
            per_step = self.task.stage_costs(x_nom[None], u_nom[None], 0, None)[0]
        rest = np.zeros(N + 1)
        rest[:N] = _remaining(per_step)
        self.rest_nominal = rest
        # t -> the inverse Gauss-Newton matrix (P, P) of a replan at t (the sensitivities G, ten
        # times its size, are rebuilt per replan instead: see _sensitivities)
        self._hessians: dict[int, np.ndarray] = {}
        self.replans_total = 0
        self.seconds = 0.0
        self.model_steps = 0

    # -- the Controller protocol ----------------------------------------------------------------

    def reset(self, runs: int) -> None:
        N, n_u = self.u_nom.shape
        r, n_y, r_z = self.A.shape[1], self.C.shape[1], self.U.shape[1]
        self.da_hat = np.zeros((runs, r))
        self.u_off = np.zeros((runs, N, n_u))       # run's plan minus the shared nominal
        self.y_off = np.zeros((runs, N + 1, n_y))
        self.z_off = np.zeros((runs, N + 1, r_z))   # POD coefficients of the run's plan minus the nominal
        self.rest = np.repeat(self.rest_nominal[None], runs, axis=0)
        self.count = np.zeros(runs, dtype=np.int64)
        self.last = np.full(runs, -self.min_gap, dtype=np.int64)
        self.nis = np.zeros((runs, self.min_gap))
        self.du_own_last = np.zeros((runs, n_u))    # the last move's deviation from the run's plan
        self.u_applied = np.zeros((runs, n_u))      # the command applied last (the rate term's)

    def control(self, k: int) -> np.ndarray:
        du = self.u_off[:, k] - rows_times(self.da_hat, self.L[k])
        if self.L_u is not None:
            du = du - rows_times(self.du_own_last, self.L_u[k])
        return du

    def update(self, k: int, du: np.ndarray, dy_next: np.ndarray) -> None:
        t = k + 1
        du_own = du - self.u_off[:, k]
        if self.L_u is not None:
            self.du_own_last = du_own
        if self.task is not None:
            self.u_applied = self.u_nom[k] + du
        dy_own = dy_next - self.y_off[:, t]
        self.da_hat, innov = kalman_step(self.da_hat, du_own, dy_own, self.A[k], self.B[k], self.C[t], self.K[t],
                                         return_innovation=True)
        if self.trigger == "innovation":
            self.nis[:, t % self.min_gap] = np.sum(rows_times(innov, self.S_y_inv[k]) * innov, axis=1)
        if t > self.N - self.min_gap:
            return
        eligible = (self.count < self.max_replans) & (t - self.last >= self.min_gap)
        if not eligible.any():
            return
        if self.trigger == "cost":
            extra = np.sum(rows_times(self.da_hat, self.S[t]) * self.da_hat, axis=1)
            fire = extra > self.threshold * self.rest[:, t]
        else:
            if t < self.min_gap:   # the window of min_gap innovations is not full yet
                return
            from scipy.stats import chi2   # imported here: ~0.5 s, which the cost trigger does without

            stat = self.nis.sum(axis=1)
            fire = chi2.sf(stat, self.C.shape[1] * self.min_gap) < self.threshold
        rows = np.flatnonzero(eligible & fire)
        if rows.size:
            t0 = time.perf_counter()
            self._replan(t, rows)
            self.seconds += time.perf_counter() - t0

    def with_model(self, model) -> "ReplanController":
        """A copy that steps ``model`` (None: no model, to send the controller to a worker, which
        attaches the one it rebuilt; a live model is never shipped)."""
        out = copy.copy(self)
        out.model = model
        return out

    def report(self) -> dict:
        """Totals over every run simulated (additive over chunks of runs): replans, their compute."""
        return {"replans": int(self.replans_total), "replan_seconds": float(self.seconds),
                "replan_model_steps": int(self.model_steps)}

    # -- replanning -----------------------------------------------------------------------------

    def _sensitivities(self, t: int) -> np.ndarray:
        """The ROM sensitivities ``G (N-t, r_z, P)`` of ``z_{t+1..N}`` to the block parameters.

        Not cached: ``N-t`` small products, cheap next to the rollouts of a replan, where a
        cache over every ``t`` that fires would hold ``~N^3 r_z / (3 block^2)`` numbers per copy
        of the controller (~370 MB on the paper's heat slab). Rebuilt, they have the same bits.
        """
        N, n_u = self.u_nom.shape
        steps = N - t
        P = -(-steps // self.block) * n_u
        G = np.zeros((steps, self.U.shape[1], P))
        M = np.zeros((self.A.shape[1], P))
        for i in range(steps):
            k = t + i
            M = self.A[k] @ M
            M[:, self._block_columns(i)] += self.B[k]
            G[i] = self.C_z[k + 1] @ M
        return G

    def _block_columns(self, i: int) -> slice:
        """The parameters of the control ``du_{t+i}`` (its block's) in a replan at ``t``."""
        n_u = self.u_nom.shape[1]
        return slice((i // self.block) * n_u, (i // self.block + 1) * n_u)

    def _gauss_newton_inverse(self, t: int, G: np.ndarray) -> np.ndarray:
        """The inverse ``(P, P)`` of the Gauss-Newton matrix shared by the runs replanning at
        ``t``, from ``G = _sensitivities(t)``; cached per ``t`` (``P^2`` numbers, a tenth of G's)."""
        H_inv = self._hessians.get(t)
        if H_inv is not None:
            return H_inv
        n_u = self.u_nom.shape[1]
        steps, _, P = G.shape
        w = task_state_weight(self.cost.weights, self.x_nom.shape[1])
        H = np.zeros((P, P))
        for i in range(steps):
            cols = self._block_columns(i)
            if self.task is None:
                H += w[t + i + 1] * G[i].T @ G[i]
                H[cols, cols] += self.cost.control_weight * np.eye(n_u)
            else:
                H += w[t + i + 1] * G[i].T @ (G[i] if self.task.G_q is None else self.task.G_q @ G[i])
                H[cols, cols] += self.task.R
                if self.task.R_d is not None:       # d (u_i - u_{i-1}) / d params, u_{t-1} applied
                    D = np.zeros((n_u, P))
                    D[:, cols] += np.eye(n_u)
                    if i > 0:
                        D[:, self._block_columns(i - 1)] -= np.eye(n_u)
                    H += D.T @ self.task.R_d @ D
        H += 1e-9 * np.trace(H) / P * np.eye(P)
        factor = cho_factor(H, lower=True)
        H_inv = cho_solve(factor, np.eye(P))
        self._hessians[t] = H_inv
        return H_inv

    def _rollout(self, x0: np.ndarray, u: np.ndarray, t: int,
                 u_prev: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """States ``(R, N-t+1, n_x)`` from ``x0`` under ``u (R, N-t, n_u)`` and their true cost
        (``u_prev (R, n_u)``: the command applied before ``u[:, 0]``, for the rate term)."""
        cost = self.cost
        R, steps = u.shape[:2]
        X = np.empty((R, steps + 1, x0.shape[1]))
        X[:, 0] = x0
        J = np.zeros(R)
        x = x0
        for i in range(steps):
            x = self.model.step(x, u[:, i], t + i)
            X[:, i + 1] = x
            J += cost.control_term(u[:, i]) + cost.state_term(t + i + 1, x)
            if cost.rate_weight is not None and t + i >= 1:
                J += cost.rate_term(u[:, i], u[:, i - 1] if i else u_prev)
        self.model_steps += R * steps
        return X, J

    def _replan(self, t: int, fired: np.ndarray) -> None:
        # z_hat of the fired runs (ascending), each with the bits rows_times gives it in the batch.
        z_hat = self.z_off[fired, t] + rows_times_at(self.da_hat[fired], fired, self.C_z[t])
        steps, n_x = self.N - t, self.x_nom.shape[1]
        G = self._sensitivities(t)
        H_inv = self._gauss_newton_inverse(t, G)
        chunk = max(1, int(2e7 // ((steps + 1) * n_x)))          # bound the stored trajectories
        for lo in range(0, fired.size, chunk):
            rows = fired[lo:lo + chunk]
            x_hat = self.x_nom[t] + _row_by_row_times(z_hat[lo:lo + chunk], self.U)
            self._replan_rows(t, rows, x_hat, G, H_inv)
        self.da_hat[fired] = 0.0
        self.nis[fired] = 0.0
        self.count[fired] += 1
        self.last[fired] = t
        self.replans_total += int(fired.size)

    def _replan_rows(self, t: int, rows: np.ndarray, x_hat: np.ndarray, G: np.ndarray,
                     H_inv: np.ndarray) -> None:
        """Gauss-Newton from ``x_hat (R_T, n_x)`` for the runs ``rows``; every product row by row.

        Only the runs whose last step lowered their cost iterate again: a run whose line search
        failed keeps its plan and trajectory, so its next gradient, step and trial rollouts would
        be the same ones, failing again (every product here is row by row, so a run's bits do not
        depend on which other runs are still iterating).
        """
        N, n_u = self.u_nom.shape
        steps = N - t
        U, target, c = self.U, self.cost.target, self.cost.control_weight
        w = task_state_weight(self.cost.weights, self.x_nom.shape[1])
        blocks = np.arange(steps) // self.block
        plan = np.clip(self.u_nom[t:] + self.u_off[rows, t:], self.lower, self.upper)
        task, u_prev = self.task, self.u_applied[rows]
        X, J = self._rollout(x_hat, plan, t, u_prev)
        going = np.arange(rows.size)                # positions (in rows) of the runs still iterating
        for _ in range(self.iterations):
            # The true cost's gradient through the ROM's Jacobian: sum_i w_i G_i' U'(x_i - target) + c E' u.
            grad = np.zeros((going.size, H_inv.shape[0]))
            for i in range(steps):
                d = X[going, i + 1] - target
                if task is not None and task.q is not None:
                    d = d * task.q
                e = _row_by_row_times(d, U.T)                              # U'(q (x_i - target))
                grad += w[t + i + 1] * _row_by_row_times(e, G[i].T)
                b = blocks[i]
                if task is None:
                    grad[:, b * n_u:(b + 1) * n_u] += c * plan[going, i]
                else:
                    task.add_control_gradient(grad, plan[going], u_prev[going], i, t, blocks)
            delta = -_row_by_row_times(grad, H_inv)                       # one inverse for all runs
            step = delta.reshape(going.size, -1, n_u)[:, blocks]           # (runs going, steps, n_u)
            improved = np.zeros(going.size, dtype=bool)
            for alpha in (1.0, 0.5, 0.25):
                todo = np.flatnonzero(~improved)                          # positions in going
                if not todo.size:
                    break
                runs = going[todo]
                trial = np.clip(plan[runs] + alpha * step[todo], self.lower, self.upper)
                X_t, J_t = self._rollout(x_hat[runs], trial, t, u_prev[runs])
                better = J_t < J[runs]
                keep = runs[better]
                plan[keep], X[keep], J[keep] = trial[better], X_t[better], J_t[better]
                improved[todo[better]] = True
            going = going[improved]
            if not going.size:
                break
        # The run's new plan, relative to the shared nominal: controls, outputs, POD coefficients.
        Y = self.model.observe(X.reshape(-1, X.shape[2])).reshape(rows.size, steps + 1, -1)
        self.u_off[rows, t:] = plan - self.u_nom[t:]
        self.y_off[rows, t:] = Y - self.y_nom[t:]
        for i in range(steps + 1):
            self.z_off[rows, t + i] = _row_by_row_times(X[:, i] - self.x_nom[t + i], U.T)
        # The cost trigger's scale follows the new plan: its remaining cost from each step on.
        if task is None:
            state = self.cost.weights[t + 1:][None] * np.mean((X[:, 1:] - target) ** 2, axis=2)
            control = c * np.sum(plan ** 2, axis=2)
            per_step = state + control
        else:
            per_step = task.stage_costs(X, plan, t, u_prev)
        self.rest[rows, t:N] = _remaining(per_step)   # rest[:, N] stays 0 (no cost after the end)


@dataclass(frozen=True)
class _Task:
    """The general task's terms a replan needs (:class:`~soc_cli.numerics.cost.TaskCost`).

    ``q`` the per-state weight (None: uniform) and ``G_q = U' diag(q) U`` in POD coordinates;
    ``R`` the control matrix, ``u_ref`` its reference (zeros: none), ``R_d`` the rate weight."""

    cost: object
    q: np.ndarray | None
    G_q: np.ndarray | None
    R: np.ndarray
    u_ref: np.ndarray
    R_d: np.ndarray | None

    @classmethod
    def of(cls, cost, U: np.ndarray, n_u: int) -> "_Task":
        ref = np.zeros(n_u) if cost.control_reference is None else np.asarray(cost.control_reference, float)
        return cls(cost, cost.state_weight, pod_state_weight(U, cost.state_weight),
                   cost.control_matrix_or_scalar(n_u), ref, cost.rate_weight)

    def stage_costs(self, X: np.ndarray, u: np.ndarray, t: int, u_prev: np.ndarray | None) -> np.ndarray:
        """``(R, steps)``: the task's cost of each step ``t + i`` of the trajectories ``X (R,
        steps+1, n_x)`` under ``u (R, steps, n_u)``: the control term of ``u_i``, the rate term of
        ``u_i - u_{i-1}`` (``u_prev`` before the first; none at step 0) and the state term of
        ``x_{i+1}``."""
        cost = self.cost
        steps = u.shape[1]
        out = np.empty(u.shape[:2])
        for i in range(steps):
            out[:, i] = cost.control_term(u[:, i]) + cost.state_term(t + i + 1, X[:, i + 1])
            if self.R_d is not None and t + i >= 1:
                out[:, i] += cost.rate_term(u[:, i], u[:, i - 1] if i else u_prev)
        return out

    def add_control_gradient(self, grad: np.ndarray, plan: np.ndarray, u_prev: np.ndarray, i: int, t: int,
                             blocks: np.ndarray) -> None:
        """Add step ``i``'s control and rate terms' half-gradient to ``grad (R, P)`` (row by
        row): ``R (u_i - u_ref)`` on ``u_i``'s block, ``R_d d_i`` on it and ``-R_d d_i`` on
        ``u_{i-1}``'s, ``d_i = u_i - u_{i-1}``."""
        n_u = plan.shape[2]
        b = blocks[i]
        grad[:, b * n_u:(b + 1) * n_u] += _row_by_row_times(plan[:, i] - self.u_ref, self.R)
        if self.R_d is None or t + i < 1:
            return
        d = _row_by_row_times(plan[:, i] - (plan[:, i - 1] if i else u_prev), self.R_d)
        grad[:, b * n_u:(b + 1) * n_u] += d
        if i:
            a = blocks[i - 1]
            grad[:, a * n_u:(a + 1) * n_u] -= d


def _remaining(per_step: np.ndarray) -> np.ndarray:
    """Cost from each step to the end: reversed cumulative sums along the last axis."""
    return np.cumsum(per_step[..., ::-1], axis=-1)[..., ::-1]


def _row_by_row_times(X: np.ndarray, M: np.ndarray) -> np.ndarray:
    """``X M'`` row by row (one small product per row): a row's bits never depend on the others,
    whichever subset of runs is being replanned."""
    return np.matmul(X[:, None, :], M.T)[:, 0, :]
