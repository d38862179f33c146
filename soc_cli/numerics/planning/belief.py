"""The belief-space objective of the optimize stage, batched over candidate controls.

:func:`make_evaluator` turns an EnKF (:func:`soc_cli.numerics.planning.enkf.propagate`) and a task cost
into the batched function the optimizers call: costs (or the residual vectors whose squared
norm is the cost) of many candidate control sequences at once, chunked to a batch budget.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from . import enkf
from ..batching import in_row_blocks
from ..cost import TaskCost

__all__ = ["make_evaluator", "cost_residuals", "belief_state_cost", "BeliefProblem"]

Evaluator = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, int]]


def make_evaluator(model, cost: TaskCost, noise: enkf.EnsembleNoise, x0: np.ndarray, max_rollouts: int,
                   residuals: bool = False) -> Evaluator:
    """``(U (C, N, n_u), start (C,)) -> (cost (C,), model_steps)``, chunked over candidates.

    With ``residuals=True`` it returns the residual vectors ``(C, n_r)`` whose squared norm is
    the cost (:func:`cost_residuals`) instead. Every chunk carries candidate 0 along (its
    prefix is what the others copy), so a chunk of ``c`` candidates runs ``c + 1`` belief
    rollouts of ``m + 1`` trajectories each.
    """
    per_candidate = noise.m + 1
    chunk = max(1, max_rollouts // per_candidate - 1)
    state_cost = belief_state_cost(cost, model.n_x)

    def run(U: np.ndarray, start: np.ndarray) -> tuple[np.ndarray, int]:
        res = enkf.propagate(model, U, x0, noise, state_cost, cost.control_term, start, keep_all=residuals)
        out = cost_residuals(cost, res.means, res.traces, U) if residuals else res.cost
        return out, res.model_steps

    def evaluate(U: np.ndarray, start: np.ndarray) -> tuple[np.ndarray, int]:
        C = U.shape[0]
        if C == 1:
            return run(U, start)
        parts, steps = [], 0
        for lo in range(1, C, chunk):
            idx = np.concatenate([[0], np.arange(lo, min(C, lo + chunk))])
            out, s = run(U[idx], start[idx])
            parts.append(out if lo == 1 else out[1:])
            steps += s
        return np.concatenate(parts), steps

    return evaluate


def cost_residuals(cost: TaskCost, means: np.ndarray, traces: np.ndarray, U: np.ndarray) -> np.ndarray:
    """Residuals ``r`` with ``||r||^2 = J``: ``(C, N n_x + N + N n_u)``.

    ``sqrt(w_k / n_x) (mu_k - target)``, ``sqrt(covariance_weight tr(Sigma_k) / n_x)`` and
    ``sqrt(control_weight) u_k``; ``means (C, N, n_x)``, ``traces (C, N)``, ``U (C, N, n_u)``.
    """
    C, N, n_x = means.shape
    state = (np.sqrt(cost.weights[1:] / n_x)[None, :, None] * (means - cost.target)).reshape(C, -1)
    cov = np.sqrt(cost.covariance_weight * np.maximum(traces, 0.0) / n_x)
    ctrl = np.sqrt(cost.control_weight) * U.reshape(C, -1)
    return np.concatenate([state, cov, ctrl], axis=1)


def belief_state_cost(cost: TaskCost, n_x: int) -> enkf.StageCost:
    """The belief-state part of the cost at time k: mean term plus the covariance term."""

    def state_cost(k: int, mu: np.ndarray, trace: np.ndarray) -> np.ndarray:
        return cost.state_term(k, mu) + cost.covariance_weight * trace / n_x

    return state_cost


@dataclass(frozen=True)
class BeliefProblem:
    """An EnKF belief-space problem: the black box, the cost, the ensemble's noise, the initial
    mean and the largest batch of one ``model.step`` call.

    The optimizers' objectives are built from it (:meth:`soc_cli.numerics.planning.optimize.Objective.from_belief`
    and its siblings).
    """

    model: Any
    cost: TaskCost
    noise: enkf.EnsembleNoise
    x0: np.ndarray
    max_rollouts: int

    def evaluator(self, residuals: bool = False) -> Evaluator:
        """The batched cost (or residual) function of candidate controls (:func:`make_evaluator`)."""
        return make_evaluator(self.model, self.cost, self.noise, self.x0, self.max_rollouts, residuals)

    def residual(self, U: np.ndarray) -> tuple[np.ndarray, int]:
        """Residuals ``r (N n_x + N + N n_u,)`` of one control sequence ``U (N, n_u)`` by the
        exact EnKF, and the model steps it took."""
        r, steps = self.evaluator(residuals=True)(U[None], np.zeros(1, dtype=int))
        return r[0], steps

    def nominal_normal_equations(self, U: np.ndarray, start: np.ndarray, step: np.ndarray,
                                 r_state: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
        """``J'J`` and ``J'r`` of the state residuals, the Jacobian taken on the noise-free rollout.

        The belief mean follows the noise-free rollout closely (the planning EnKF updates with
        the noise-free nominal observations), so ``d mu_k / dz_p`` is approximated by
        ``(x_k(U_p) - x_k(U_0)) / step_p`` on noise-free rollouts: one rollout per parameter
        instead of ``m + 1``. The products are accumulated one time step at a time, so the memory
        is ``P n_x + P^2``, never the ``P x N n_x`` Jacobian; each perturbed rollout joins at its
        start time from a copy of the reference's state.

        Parameters
        ----------
        U : (P+1, N, n_u) candidate controls, candidate 0 the current point, candidate ``p``
            perturbing parameter ``p - 1`` (as :func:`soc_cli.numerics.planning.optimize.perturbations`)
        start : (P+1,) non-decreasing first step each candidate differs from candidate 0
        step : (P,) signed perturbation sizes
        r_state : (N, n_x) state residuals ``sqrt(w_k / n_x) (mu_k - target)``, k = 1..N

        Returns
        -------
        JtJ (P, P), Jtr (P,), model_steps
        """
        C, N, n_u = U.shape
        P = C - 1
        n_x = self.x0.shape[0]
        root_w = np.sqrt(self.cost.weights[1:] / n_x)
        X = np.empty((C, n_x))
        X[0] = self.x0
        JtJ = np.zeros((P, P))
        Jtr = np.zeros(P)
        steps = 0
        active = 1
        for k in range(N):
            joining = int(np.searchsorted(start, k, side="right"))
            if joining > active:
                X[active:joining] = X[0]
                active = joining
            X[:active] = in_row_blocks(self.model.step, X[:active], U[:active, k], k, self.max_rollouts)
            steps += active
            a = active - 1                   # perturbed rows that differ from the reference
            if a:
                D = (X[1:active] - X[0]) * (root_w[k] / step[:a, None])
                JtJ[:a, :a] += D @ D.T
                Jtr[:a] += D @ r_state[k]
        return JtJ, Jtr, steps

