"""The task cost, in belief space (optimize) and on the true state (evaluate).

Belief-space cost of a control sequence ``u_0..u_{N-1}`` with belief ``(mu_k, Sigma_k)``::

    J = sum_{k=1..N} w_k mean_i q_i (mu_{k,i} - target_i)^2
        + sum_{k=0..N-1} (u_k - u_ref)' R (u_k - u_ref)
        + sum_{k=1..N-1} (u_k - u_{k-1})' R_d (u_k - u_{k-1})
        + sum_{k=0..N-1} s_k (z_k - r_k)' W_z (z_k - r_k),      z_k = performance(mu_k, u_k)
        + covariance_weight * sum_{k=1..N} tr(Sigma_k) / n_x

with ``w_k = hold_weight`` for ``t_k = k dt >= hold_start`` and ``transient_weight`` before
(``s_k`` the same schedule before the state weight's scale is folded in), ``q`` the state weight
(1 by default: the mean square over all states), ``R = control_weight I`` by default and no
reference, rate weight or performance term. The performance term is the LQ standard form on the
pairs ``(x_k, u_k)``, ``k < N``: with ``z = C_1 x + D_12 u`` it is ``x'Qx + u'Ru + 2 x'Su``
(``Q = C_1' W_z C_1``, ``R = D_12' W_z D_12``, ``S = C_1' W_z D_12``).

The realized task cost of one run replaces ``mu_k`` by the true state ``x_k`` and drops the
covariance term (it has no meaning for one run). The band (if any) is the task's success test:
within ``target +/- band`` at every ``t_k >= hold_start`` — every state the task weighs (all of
them with a uniform weight, the region's with a region), or, when the task is stated on the
performance outputs, every performance output within ``r_k +/- band`` at the hold steps
``k < N``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .simulation.kernels import state_terms

__all__ = ["TaskCost", "PerformanceTask", "bound_arrays"]


@dataclass(frozen=True)
class PerformanceTask:
    """The task's part on the model's performance outputs ``z_k = performance(x_k, u_k)``.

    Attributes
    ----------
    weight : (n_z, n_z) array
        ``W_z``, symmetric PSD.
    target : (N, n_z) array
        ``r_k``, the reference at each step ``k < N`` (a constant, or a time table interpolated).
    lower, upper : (n_z,) arrays or None
        Output bounds (held softly by mpc; counted by ``constraint_violation_fraction``).
    bounds_hold_only : bool
        The bounds hold over the hold window only (else at every step).
    """

    weight: np.ndarray
    target: np.ndarray
    lower: np.ndarray | None = None
    upper: np.ndarray | None = None
    bounds_hold_only: bool = False

    @property
    def n_z(self) -> int:
        return self.weight.shape[0]

    @property
    def weighted(self) -> bool:
        """Whether the task weighs the outputs (not merely bounds them)."""
        return bool(np.any(self.weight != 0))

    @property
    def bounded(self) -> bool:
        return self.lower is not None or self.upper is not None


@dataclass(frozen=True)
class TaskCost:
    """A resolved task cost on a horizon of ``N`` steps.

    Attributes
    ----------
    target : (n_x,) array
    weights : (N+1,) array
        ``w_k`` times the state weight's scale (a scalar ``state_weight``); ``weights[0]`` is
        unused (the initial state is not controllable).
    control_weight, covariance_weight : float
        ``control_weight`` is the scalar of ``R = control_weight I`` (with a matrix, the mean of
        its diagonal; :attr:`control_matrix` holds the matrix).
    band : float or None
        Half-width of the success band, or None.
    hold : (N+1,) bool array
        The time steps of the hold window (where the band is checked).
    u_lower, u_upper : (n_u,) arrays or None
    state_weight : (n_x,) array or None
        ``q_i`` of a per-state weight (a list or a region); None: uniform (scalar, folded into
        ``weights``: the default path stays a scalar operation).
    schedule : (N+1,) array or None
        ``s_k``, the task's schedule without the state weight's scale (the performance term's);
        None: ``weights``.
    control_matrix : (n_u, n_u) array or None
        ``R`` when it is not ``control_weight I``.
    control_reference : (n_u,) array or None
        ``u_ref`` (the control term charges ``u - u_ref``).
    rate_weight : (n_u, n_u) array or None
        ``R_d`` on ``u_k - u_{k-1}``, ``k >= 1``.
    performance : PerformanceTask or None
        The part on the model's performance outputs.
    rate_limit : (n_u,) array or None
        The largest ``|u_k - u_{k-1}|``, ``k >= 1`` (``inf``: none), held softly by mpc.
    """

    target: np.ndarray
    weights: np.ndarray
    control_weight: float
    covariance_weight: float
    band: float | None
    hold: np.ndarray
    u_lower: np.ndarray | None
    u_upper: np.ndarray | None
    state_weight: np.ndarray | None = None
    schedule: np.ndarray | None = None
    control_matrix: np.ndarray | None = None
    control_reference: np.ndarray | None = None
    rate_weight: np.ndarray | None = None
    performance: PerformanceTask | None = None
    rate_limit: np.ndarray | None = None

    @classmethod
    def build(
        cls, *, target: np.ndarray, N: int, dt: float, hold_start: float, transient_weight: float,
        hold_weight: float, control_weight: float | np.ndarray, covariance_weight: float, band: float | None,
        u_lower: np.ndarray | None, u_upper: np.ndarray | None, state_weight: float | np.ndarray = 1.0,
        control_reference: np.ndarray | None = None, rate_weight: np.ndarray | None = None,
        performance: PerformanceTask | None = None, rate_limit: np.ndarray | None = None,
    ) -> "TaskCost":
        """The cost from the resolved settings. ``state_weight`` a scalar (folded into the
        schedule) or ``(n_x,)``; ``control_weight`` a scalar or ``(n_u, n_u)``."""
        t = np.arange(N + 1) * dt
        # A small tolerance so that hold_start = 37.5 at dt = 0.25 includes k = 150 exactly.
        hold = t >= hold_start - 1e-9 * max(1.0, dt)
        weights = np.where(hold, hold_weight, transient_weight).astype(float)
        schedule = None
        q = np.asarray(state_weight, float)
        if q.ndim == 0:
            if float(q) != 1.0:
                schedule = weights
                weights = weights * float(q)
            q = None
        else:
            schedule = weights
        cw = np.asarray(control_weight, float)
        matrix = None
        if cw.ndim == 2:
            matrix = cw
            cw = float(np.mean(np.diag(cw)))
        return cls(np.asarray(target, float), weights, float(cw), float(covariance_weight),
                   None if band is None else float(band), hold, u_lower, u_upper, q, schedule, matrix,
                   control_reference, rate_weight, performance, rate_limit)

    @property
    def N(self) -> int:
        return self.weights.shape[0] - 1

    @property
    def w(self) -> np.ndarray:
        """``s_k`` (N+1,): the schedule of the performance term."""
        return self.weights if self.schedule is None else self.schedule

    @property
    def simple(self) -> bool:
        """Today's task: uniform state weight, ``control_weight ||u||^2``, nothing else."""
        return (self.state_weight is None and self.control_matrix is None and self.control_reference is None
                and self.rate_weight is None and self.performance is None and self.rate_limit is None)

    @property
    def on_performance(self) -> bool:
        """The task is stated on the performance outputs (it weighs them)."""
        return self.performance is not None and self.performance.weighted

    def control_matrix_or_scalar(self, n_u: int) -> np.ndarray:
        """``R (n_u, n_u)``."""
        return self.control_matrix if self.control_matrix is not None else self.control_weight * np.eye(n_u)

    def state_term(self, k: int, mu: np.ndarray) -> np.ndarray:
        """``w_k mean_i q_i (mu_i - target_i)^2`` for a batch ``mu (B, n_x)`` -> ``(B,)``."""
        if self.state_weight is None:
            fused = state_terms(mu, self.target, self.weights[k])     # numpy's bits, one pass
            if fused is not None:
                return fused
        d2 = (mu - self.target) ** 2
        if self.state_weight is None:
            return self.weights[k] * np.mean(d2, axis=-1)
        return self.weights[k] * np.mean(d2 * self.state_weight, axis=-1)

    def control_term(self, u: np.ndarray) -> np.ndarray:
        """``(u - u_ref)' R (u - u_ref)`` (``control_weight ||u||^2`` by default) for
        ``u (B, n_u)`` -> ``(B,)``."""
        if self.control_matrix is None and self.control_reference is None:
            return self.control_weight * np.sum(u * u, axis=-1)
        d = u if self.control_reference is None else u - self.control_reference
        if self.control_matrix is None:
            return self.control_weight * np.sum(d * d, axis=-1)
        return np.einsum("bi,ij,bj->b", d, self.control_matrix, d)

    def rate_term(self, u: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """``(u - u_prev)' R_d (u - u_prev)`` -> ``(B,)`` (zeros without a rate weight)."""
        if self.rate_weight is None:
            return np.zeros(u.shape[0])
        d = u - u_prev
        return np.einsum("bi,ij,bj->b", d, self.rate_weight, d)

    def performance_term(self, k: int, z: np.ndarray) -> np.ndarray:
        """``s_k (z - r_k)' W_z (z - r_k)`` for ``z (B, n_z)`` at step ``k < N`` -> ``(B,)``."""
        p = self.performance
        d = z - p.target[k]
        return self.w[k] * np.einsum("bi,ij,bj->b", d, p.weight, d)

    def state_in_band(self, x: np.ndarray) -> np.ndarray:
        """``(B,)`` bool: every state the task weighs within the band."""
        inside = np.abs(x - self.target) <= self.band
        if self.state_weight is not None:
            inside = inside | (self.state_weight <= 0)
        return np.all(inside, axis=1)

    def performance_in_band(self, k: int, z: np.ndarray) -> np.ndarray:
        """``(B,)`` bool: every performance output within ``r_k +/- band``."""
        return np.all(np.abs(z - self.performance.target[k]) <= self.band, axis=1)

    def bounds_apply(self, k: int) -> bool:
        """Whether the output bounds hold at step ``k``."""
        p = self.performance
        return p is not None and p.bounded and (not p.bounds_hold_only or bool(self.hold[k]))

    def violated(self, z: np.ndarray, slack: float = 0.0) -> np.ndarray:
        """``(B,)`` bool: a performance output outside its bounds by more than ``slack``."""
        p = self.performance
        out = np.zeros(z.shape[0], dtype=bool)
        if p.lower is not None:
            out |= np.any(z < p.lower - slack, axis=1)
        if p.upper is not None:
            out |= np.any(z > p.upper + slack, axis=1)
        return out

    def rate_violated(self, u: np.ndarray, u_prev: np.ndarray, slack: float = 0.0) -> np.ndarray:
        """``(B,)`` bool: a move ``|u - u_prev|`` above the rate limit by more than ``slack``."""
        return np.any(np.abs(u - u_prev) > self.rate_limit + slack, axis=1)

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
