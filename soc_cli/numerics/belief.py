"""The belief-space objective of the optimize stage, batched over candidate controls.

:func:`make_evaluator` turns an EnKF (:func:`soc_cli.numerics.enkf.propagate`) and a task cost
into the batched function the optimizers call: costs (or the residual vectors whose squared
norm is the cost) of many candidate control sequences at once, chunked to a batch budget.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from . import enkf
from .cost import TaskCost

__all__ = ["make_evaluator", "cost_residuals", "belief_state_cost"]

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
