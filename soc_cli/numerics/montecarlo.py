"""Monte Carlo closed-loop runs on the true nonlinear black box (paper Algorithm 3).

Every run draws its own noise from its own child of the seed (``SeedSequence.spawn``), so a
run's noise does not depend on the batch it is simulated in, and every controller meets the
same noise realizations (a paired comparison). Runs are batched; statistics over runs are
accumulated in fixed blocks of runs in run order, so every array is bit-identical whatever the
batch size (a multiple of the block).

Controllers act on deviations from the nominal: ``u_k = u_nominal_k + du_k``,
``dy_k = y_k - observe(x_nominal_k)``; process noise ``w ~ N(0, W)`` is added to the control
before ``step``, measurement noise ``v ~ N(0, V)`` to the output of ``observe``.

With actuator bounds (saturation), the applied command is ``clip(u_nominal_k + du_k)``; the
process noise still enters after it (a disturbance, not a command), the cost is charged on the
applied command, and the controller is told the applied deviation ``clip(...) - u_nominal_k``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .lqg import TILE

__all__ = ["RunNoise", "MonteCarloStats", "simulate", "BLOCK"]

BLOCK = 50  # runs per statistics block (batch sizes are rounded to a multiple of it)
assert BLOCK % TILE == 0, "batches must keep every run's position within the LQG's BLAS tiles"


@dataclass(frozen=True)
class RunNoise:
    """Noise of the runs ``[lo, hi)``: ``x0 (R, n_x)``, ``w (N, R, n_u)``, ``v (N+1, R, n_y)``."""

    x0: np.ndarray
    w: np.ndarray
    v: np.ndarray

    @classmethod
    def draw(cls, seed: int, lo: int, hi: int, total: int, N: int, initial_std: np.ndarray,
             W_sqrt: np.ndarray, V_sqrt: np.ndarray) -> "RunNoise":
        children = np.random.SeedSequence(seed).spawn(total)[lo:hi]
        n_x, n_u, n_y = initial_std.shape[0], W_sqrt.shape[0], V_sqrt.shape[0]
        R = hi - lo
        x0 = np.zeros((R, n_x))
        w = np.empty((N, R, n_u))
        v = np.empty((N + 1, R, n_y))
        draw_x0 = bool(np.any(initial_std > 0))
        for r, child in enumerate(children):
            g = np.random.default_rng(child)
            w[:, r] = g.standard_normal((N, n_u)) @ W_sqrt.T
            v[:, r] = g.standard_normal((N + 1, n_y)) @ V_sqrt.T
            if draw_x0:
                x0[r] = g.standard_normal(n_x) * initial_std
        return cls(x0, w, v)


@dataclass
class MonteCarloStats:
    """What :func:`simulate` returns for one controller.

    Attributes
    ----------
    cost : (runs,) realized task cost on the true state
    in_band : (runs,) bool or None
    error_mean, error_std : (N+1, n_x) mean and standard deviation over runs of ``x - x_nominal``
    sq_error_sum : float, sum over runs, time and states of ``(x - x_nominal)^2``
    first_run_error : (N+1, n_x) ``x - x_nominal`` of run 0
    control_mean, control_std : (N, n_u) of the applied control ``u_nominal + du``
    saturated : (N, n_u) int, the runs whose command was clipped, per step and input
    model_steps : int
    extras : dict, what the controller reports about itself (``Controller.report()``, if any)
    """

    cost: np.ndarray
    in_band: np.ndarray | None
    error_mean: np.ndarray
    error_std: np.ndarray
    sq_error_sum: float
    first_run_error: np.ndarray
    control_mean: np.ndarray
    control_std: np.ndarray
    saturated: np.ndarray
    model_steps: int = 0
    extras: dict = field(default_factory=dict)

    @property
    def rms_error(self) -> float:
        return float(np.sqrt(self.sq_error_sum / (self.cost.size * self.error_mean.size)))

    @property
    def saturated_fraction(self) -> float:
        """Share of run x step x input commands clipped to the bounds."""
        return float(self.saturated.sum() / (self.cost.size * self.saturated.size))


def simulate(model, controller, x_nom: np.ndarray, u_nom: np.ndarray, y_nom: np.ndarray, cost, runs: int,
             seed: int, initial_std: np.ndarray, W_sqrt: np.ndarray, V_sqrt: np.ndarray, batch: int,
             progress=None, bounds: tuple[np.ndarray | None, np.ndarray | None] | None = None) -> MonteCarloStats:
    """Monte Carlo runs of one controller on the black box.

    Parameters
    ----------
    model : black box (``step``, ``observe``)
    controller : a :class:`soc_cli.numerics.controllers.Controller` (``reset``, ``control``, ``update``)
    x_nom : (N+1, n_x) noise-free nominal state; ``u_nom (N, n_u)``; ``y_nom (N+1, n_y)``
    cost : TaskCost (``state_term``, ``control_term``, ``band``, ``hold``, ``target``)
    runs, seed : int
    initial_std : (n_x,) standard deviations of the initial state's deviation
    W_sqrt, V_sqrt : square roots of ``W`` and ``V``
    batch : int
        Runs per batch (rounded down to a multiple of :data:`BLOCK`, at least one block).
    progress : callable ``(runs_done)`` or None
    bounds : ``(lower, upper)``, each (n_u,) or None, to clip the applied command to (saturation);
        None applies every command as it is
    """
    N, n_u = u_nom.shape
    n_x = x_nom.shape[1]
    batch = max(BLOCK, (batch // BLOCK) * BLOCK)
    cost_all = np.empty(runs)
    band_all = np.ones(runs, dtype=bool) if cost.band is not None else None
    err_sum = np.zeros((N + 1, n_x))
    err_sq = np.zeros((N + 1, n_x))
    u_sum = np.zeros((N, n_u))
    u_sq = np.zeros((N, n_u))
    first = np.empty((N + 1, n_x))
    saturated = np.zeros((N, n_u), dtype=np.int64)
    lower, upper = bounds if bounds is not None else (None, None)
    clip = lower is not None or upper is not None
    lower = np.full(n_u, -np.inf) if lower is None else np.asarray(lower, float)
    upper = np.full(n_u, np.inf) if upper is None else np.asarray(upper, float)
    steps = 0

    def accumulate(k: int, e: np.ndarray, total: np.ndarray, squares: np.ndarray) -> None:
        # Fixed blocks in run order: the sums do not depend on the batch size.
        for b in range(0, e.shape[0], BLOCK):
            blk = e[b:b + BLOCK]
            total[k] += blk.sum(axis=0)
            squares[k] += (blk * blk).sum(axis=0)

    for lo in range(0, runs, batch):
        hi = min(runs, lo + batch)
        R = hi - lo
        noise = RunNoise.draw(seed, lo, hi, runs, N, initial_std, W_sqrt, V_sqrt)
        x = x_nom[0] + noise.x0
        controller.reset(R)
        J = np.zeros(R)
        inside = np.ones(R, dtype=bool)
        e = x - x_nom[0]
        accumulate(0, e, err_sum, err_sq)
        if lo == 0:
            first[0] = e[0]
        for k in range(N):
            du = controller.control(k)
            u = u_nom[k] + du
            if clip:
                applied = np.clip(u, lower, upper)
                hit = applied != u
                if hit.any():
                    saturated[k] += hit.sum(axis=0)
                    u = applied
                    du = u - u_nom[k]
            x = model.step(x, u + noise.w[k], k)
            steps += R
            y = model.observe(x) + noise.v[k + 1]
            controller.update(k, du, y - y_nom[k + 1])
            J += cost.control_term(u) + cost.state_term(k + 1, x)
            if band_all is not None and cost.hold[k + 1]:
                inside &= np.all(np.abs(x - cost.target) <= cost.band, axis=1)
            e = x - x_nom[k + 1]
            accumulate(k + 1, e, err_sum, err_sq)
            accumulate(k, u, u_sum, u_sq)
            if lo == 0:
                first[k + 1] = e[0]
        cost_all[lo:hi] = J
        if band_all is not None:
            band_all[lo:hi] = inside
        if progress is not None:
            progress(hi)
    mean, std = _mean_std(err_sum, err_sq, runs)
    u_mean, u_std = _mean_std(u_sum, u_sq, runs)
    report = getattr(controller, "report", None)
    return MonteCarloStats(cost_all, band_all, mean, std, float(err_sq.sum()), first, u_mean, u_std, saturated,
                           steps, dict(report()) if report is not None else {})


def _mean_std(total: np.ndarray, squares: np.ndarray, runs: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean and sample standard deviation over runs from the sums of values and squares."""
    mean = total / runs
    var = np.maximum(squares / runs - mean**2, 0.0) * (runs / max(runs - 1, 1))
    return mean, np.sqrt(var)
