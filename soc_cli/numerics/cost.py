"""The task cost, in belief space (optimize) and on the true state (evaluate).

Belief-space cost of a control sequence ``u_0..u_{N-1}`` with belief ``(mu_k, Sigma_k)``::

    J = sum_{k=1..N} w_k mean_i (mu_{k,i} - target_i)^2
        + control_weight * sum_{k=0..N-1} ||u_k||^2
        + covariance_weight * sum_{k=1..N} tr(Sigma_k) / n_x

with ``w_k = hold_weight`` for ``t_k = k dt >= hold_start`` and ``transient_weight`` before.
The realized task cost of one run replaces ``mu_k`` by the true state ``x_k`` and drops the
covariance term (it has no meaning for one run). The band (if any) is the task's success test:
every state within ``target +/- band`` at every ``t_k >= hold_start``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["TaskCost", "bound_arrays"]


@dataclass(frozen=True)
class TaskCost:
    """A resolved task cost on a horizon of ``N`` steps.

    Attributes
    ----------
    target : (n_x,) array
    weights : (N+1,) array
        ``w_k``; ``weights[0]`` is unused (the initial state is not controllable).
    control_weight, covariance_weight : float
    band : float or None
        Half-width of the success band, or None.
    hold : (N+1,) bool array
        The time steps of the hold window (where the band is checked).
    u_lower, u_upper : (n_u,) arrays or None
    """

    target: np.ndarray
    weights: np.ndarray
    control_weight: float
    covariance_weight: float
    band: float | None
    hold: np.ndarray
    u_lower: np.ndarray | None
    u_upper: np.ndarray | None

    @classmethod
    def build(
        cls, *, target: np.ndarray, N: int, dt: float, hold_start: float, transient_weight: float,
        hold_weight: float, control_weight: float, covariance_weight: float, band: float | None,
        u_lower: np.ndarray | None, u_upper: np.ndarray | None,
    ) -> "TaskCost":
        t = np.arange(N + 1) * dt
        # A small tolerance so that hold_start = 37.5 at dt = 0.25 includes k = 150 exactly.
        hold = t >= hold_start - 1e-9 * max(1.0, dt)
        weights = np.where(hold, hold_weight, transient_weight).astype(float)
        return cls(np.asarray(target, float), weights, float(control_weight), float(covariance_weight),
                   None if band is None else float(band), hold, u_lower, u_upper)

    @property
    def N(self) -> int:
        return self.weights.shape[0] - 1

    def state_term(self, k: int, mu: np.ndarray) -> np.ndarray:
        """``w_k mean_i (mu_i - target_i)^2`` for a batch ``mu (B, n_x)`` -> ``(B,)``."""
        return self.weights[k] * np.mean((mu - self.target) ** 2, axis=-1)

    def control_term(self, u: np.ndarray) -> np.ndarray:
        """``control_weight ||u||^2`` for ``u (B, n_u)`` -> ``(B,)``."""
        return self.control_weight * np.sum(u * u, axis=-1)

    def clip(self, u: np.ndarray) -> np.ndarray:
        """Project controls onto the bounds (no-op without bounds)."""
        lo = -np.inf if self.u_lower is None else self.u_lower
        hi = np.inf if self.u_upper is None else self.u_upper
        return np.clip(u, lo, hi)


def bound_arrays(bounds: tuple[np.ndarray | None, np.ndarray | None] | None,
                 n_u: int) -> tuple[np.ndarray, np.ndarray]:
    """``(lower, upper)``, each ``(n_u,)``, of a pair of optional control bounds (or None: no
    bounds), with ``-inf`` / ``+inf`` where a side has none."""
    lo, hi = bounds if bounds is not None else (None, None)
    return (np.full(n_u, -np.inf) if lo is None else np.asarray(lo, float),
            np.full(n_u, np.inf) if hi is None else np.asarray(hi, float))
