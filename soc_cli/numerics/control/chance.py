"""The band as a chance constraint: the closed loop's predicted in-band probability, and the
rounds' search over the planning offset.

:func:`predict` runs a feedback controller on the ROM as the plant (a Monte Carlo on the
surrogate, batched over runs), with the actuators clipped as in the true Monte Carlo::

    u_k        = clip(u_nominal_k + du_k)          du_k = controller.control(k), then the applied one
    da_{k+1}   = A_k da_k + B_k (du_k + w_k)       w_k ~ N(0, W)
    dy_{k+1}   = C_{k+1} da_{k+1} + v_{k+1}        v ~ N(0, V), told to the controller
    x_{k+1}    = x_nominal_{k+1} + U C_z,{k+1} da_{k+1}    the field, through the POD basis U

so the bias and the spread that clipping adds are in it (a Gaussian recursion would miss both).
The field is rebuilt per run and step as an ``(R, n_x)`` batch (never an ``n_x x n_x``
matrix), and the band is tested on every state as evaluate tests it. What it leaves out: the
initial state's spread (the ROM has no coordinates for it: it is assumed to have decayed by the
hold), the field outside the POD basis, and the black box's nonlinearity around the nominal.

:func:`shift_fractions` reads a prediction as a function of a uniform shift ``d`` of the field
(each run is in band for ``d`` in an interval), and :func:`propose` uses it to choose the next
round's planning offset; :func:`best_round` picks the round to keep.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..cost import TaskCost, bound_arrays
from ..linear import ROM, Nominal, NoiseModel

__all__ = ["Prediction", "predict", "reshape", "shift_fractions", "RoundRecord", "meets", "required", "propose", "best_round",
           "PREDICT_BATCH", "MARGIN_Z"]

PREDICT_BATCH = 1000    # surrogate runs per batch (each batch draws from its own child of the seed)
# The margin for the prediction's own Monte Carlo noise, in binomial standard errors at p
# (:func:`required`). Off by default (0): on the paper config the predicted share of the best
# uniform offset plateaus at 95.1-95.5 % while the cost climbs steeply past -0.23 F, so any margin
# moved the plan past the cost the hand search allows (1.645 se on 4000 runs: -0.33 F, measured
# 95.6 % in band at 164.0; 1 se on 16000 runs: p = 0.95 out of reach, kept -0.29 F at a predicted
# 162.3), and the prediction's model error (about a point) is larger than its sampling noise.
MARGIN_Z = 0.0


@dataclass(frozen=True)
class Prediction:
    """What :func:`predict` gives for one controller.

    Attributes
    ----------
    cost : (runs,) the task cost of each surrogate run (on the rebuilt field and the applied command)
    hot, cold : (runs,) per run, the max and the min over the hold window and the states of
        ``x - target``
    band : float, the band's half-width
    saturated_fraction : float, the share of run x step x input commands clipped
    mean_error : (N+1,) the mean over runs and states of ``x - x_nominal`` at each step
    hold_bias : (n_x,) or None, per state the mean over runs and the hold's steps of ``x - target``
        (the closed loop's bias in the hold: the nominal's own distance from the target and what
        clipping adds)
    """

    cost: np.ndarray
    hot: np.ndarray
    cold: np.ndarray
    band: float
    saturated_fraction: float
    mean_error: np.ndarray
    hold_bias: np.ndarray | None = None

    @property
    def in_band(self) -> np.ndarray:
        """``(runs,)`` bool: every state within the band at every step of the hold."""
        return (self.hot <= self.band) & (self.cold >= -self.band)

    @property
    def in_band_fraction(self) -> float:
        return float(self.in_band.mean())

    @property
    def expected_cost(self) -> float:
        return float(self.cost.mean())


def predict(rom: ROM, controller, nominal: Nominal, cost: TaskCost, noise: NoiseModel,
            bounds: tuple[np.ndarray | None, np.ndarray | None] | None, runs: int,
            seed: int | tuple[int, ...]) -> Prediction:
    """The closed loop's distribution around the nominal, by a Monte Carlo on the ROM.

    Parameters
    ----------
    rom : ROM, with its performance outputs ``C_z`` and their POD basis ``U`` (the field is
        rebuilt as ``x_nominal + U C_z da``)
    controller : a controller of :mod:`~soc_cli.numerics.control.controllers` (``reset``,
        ``control``, ``update``) that acts on ``du`` and ``dy`` alone (not one that steps the black
        box); it is reset here
    nominal : Nominal, with its states ``x (N+1, n_x)``
    cost : TaskCost, the task (its target, band, hold window and weights)
    noise : NoiseModel, ``W_sqrt`` and ``V_sqrt`` of the runs' noise
    bounds : ``(lower, upper)`` the applied command is clipped to, or None
    runs, seed : how many surrogate runs, and the seed of their noise

    Returns
    -------
    Prediction
    """
    if rom.C_z is None or rom.pod_basis is None:
        raise ValueError("predict: the ROM has no performance outputs C_z (and POD basis) to rebuild the field from")
    if cost.band is None:
        raise ValueError("predict: the task has no band to predict the share of runs in")
    x_nom, u_nom = nominal.states, nominal.u
    N, n_u = u_nom.shape
    if rom.N != N or x_nom.shape[1] != rom.pod_basis.shape[0]:
        raise ValueError(f"predict: the ROM (N = {rom.N}, n_x = {rom.pod_basis.shape[0]}) does not fit the nominal "
                         f"(N = {N}, n_x = {x_nom.shape[1]})")
    if runs < 1:
        raise ValueError(f"predict: runs must be at least 1, got {runs}")
    A, B, C, C_z, U = rom.A, rom.B, rom.C, rom.C_z, rom.pod_basis
    clip = bounds is not None and any(b is not None for b in bounds)
    lower, upper = bound_arrays(bounds, n_u)
    band, target, hold = cost.band, cost.target, cost.hold
    J = np.empty(runs)
    hot = np.full(runs, -np.inf)
    cold = np.full(runs, np.inf)
    saturated = 0
    err_sum = np.zeros(N + 1)
    bias_sum = np.zeros(x_nom.shape[1])
    children = np.random.SeedSequence(seed).spawn(-(-runs // PREDICT_BATCH))
    for b, child in enumerate(children):
        lo, hi = b * PREDICT_BATCH, min(runs, (b + 1) * PREDICT_BATCH)
        R = hi - lo
        g = np.random.default_rng(child)
        w = g.standard_normal((N, R, n_u)) @ noise.W_sqrt.T
        v = g.standard_normal((N + 1, R, noise.n_y)) @ noise.V_sqrt.T
        da = np.zeros((R, rom.r))
        controller.reset(R)
        Jb = np.zeros(R)
        hb, cb = np.full(R, -np.inf), np.full(R, np.inf)
        for k in range(N):
            du = controller.control(k)
            if clip:
                applied = np.clip(u_nom[k] + du, lower, upper)
                off = np.abs(applied - u_nom[k] - du) > 1e-12 * np.maximum(1.0, np.abs(applied))
                saturated += int(np.count_nonzero(off))
                du = applied - u_nom[k]
            Jb += cost.control_term(u_nom[k] + du)
            da = da @ A[k].T + (du + w[k]) @ B[k].T
            controller.update(k, du, da @ C[k + 1].T + v[k + 1])
            dx = (da @ C_z[k + 1].T) @ U.T
            err_sum[k + 1] += dx.mean(axis=1).sum()
            x = x_nom[k + 1] + dx
            Jb += cost.state_term(k + 1, x)
            if hold[k + 1]:
                e = x - target
                bias_sum += e.sum(axis=0)
                np.maximum(hb, e.max(axis=1), out=hb)
                np.minimum(cb, e.min(axis=1), out=cb)
        J[lo:hi], hot[lo:hi], cold[lo:hi] = Jb, hb, cb
    n_hold = max(1, int(np.count_nonzero(hold[1:])))
    return Prediction(J, hot, cold, float(band), saturated / (runs * N * n_u), err_sum / runs,
                      bias_sum / (runs * n_hold))


def reshape(shape: np.ndarray | None, pred: Prediction) -> np.ndarray:
    """The next round's per-state planning offsets (``cost.band_offsets: per_state``).

    ``shape - (b - mean(b))`` with ``b`` the last prediction's ``hold_bias``: a fixed-point step
    that moves each state's planning target against the closed loop's predicted mean error in the
    hold, less its mean over the states (the uniform part is the planning offset's, chosen by
    :func:`propose`). Where the closed loop's mean is flat over the field, the shape stays.
    """
    if pred.hold_bias is None:
        raise ValueError("reshape: the prediction has no hold_bias")
    b = np.asarray(pred.hold_bias, float)
    base = np.zeros_like(b) if shape is None else np.asarray(shape, float)
    return base - (b - b.mean())


def shift_fractions(pred: Prediction, shifts: np.ndarray) -> np.ndarray:
    """The predicted in-band share if every run's field were shifted by ``d``, for each ``d`` of
    ``shifts`` ``(m,)`` -> ``(m,)``.

    Run ``i`` is in band for ``d`` in ``[-band - cold_i, band - hot_i]`` (empty when its spread
    exceeds the band): the share is the count of intervals holding ``d``. A planning offset moves
    the nominal, and the feedback's headroom with it; this reads only the first effect.
    """
    a = -pred.band - pred.cold
    b = pred.band - pred.hot
    ok = a <= b
    a, b = np.sort(a[ok]), np.sort(b[ok])
    d = np.asarray(shifts, float)
    inside = np.searchsorted(a, d, side="right") - np.searchsorted(b, d, side="left")
    return inside / pred.hot.size


@dataclass(frozen=True)
class RoundRecord:
    """One round: the planning offset it planned with, its predicted in-band share and expected
    cost, whether it meets the requirement (:func:`meets`), and the model steps it spent."""

    offset: float
    probability: float
    cost: float
    meets: bool
    model_steps: int = 0


def required(p: float, runs: int | None, z: float = MARGIN_Z) -> float:
    """The predicted share a prediction from ``runs`` surrogate runs must reach to meet ``p``.

    ``p + z sqrt(p (1 - p) / runs)``: the one-sided binomial test of "the ROM closed loop's true
    share exceeds p" at level ``Phi(-z)`` (``Phi(-z)``: 16 % at ``z = 1``, 5 % at 1.645), with the standard error
    taken at the boundary ``p`` (the test's null; it does not shrink when the estimate does, as
    ``p_hat``'s own would near 1). At ``p = 0.95``, 4000 runs and ``z = 1`` the margin is 0.34
    points; with ``runs`` None or ``z = 0`` (the default, :data:`MARGIN_Z`) there is none.
    """
    if runs is not None and runs < 1:
        raise ValueError(f"required: runs must be at least 1, got {runs}")
    if runs is None or z == 0.0:
        return float(p)
    return float(p + z * np.sqrt(p * (1.0 - p) / runs))


def meets(probability: float, p: float, runs: int | None = None, z: float = MARGIN_Z) -> bool:
    """Whether a share predicted from ``runs`` surrogate runs meets the requirement ``p``, with the
    margin of :func:`required` for the prediction's own Monte Carlo noise (none when ``runs`` is
    None)."""
    return bool(probability >= required(p, runs, z))


def best_round(rounds: list[RoundRecord]) -> int:
    """The round to keep: the least predicted cost among those that meet the requirement, else
    the highest predicted share (the lower cost among equal shares)."""
    meeting = [i for i, r in enumerate(rounds) if r.meets]
    if meeting:
        return min(meeting, key=lambda i: (rounds[i].cost, i))
    return max(range(len(rounds)), key=lambda i: (rounds[i].probability, -rounds[i].cost, -i))


def propose(rounds: list[RoundRecord], last: Prediction, aim: float, tol: float) -> float | None:
    """The next round's planning offset, or None when the rounds should stop.

    Parameters
    ----------
    rounds : the rounds so far (the first planned with offset 0)
    last : the prediction of the last round
    aim : the share a round must be predicted to reach (:func:`required`: ``p`` and the margin
        for the prediction's noise)
    tol : the smallest change of offset worth a round (units of the state)

    Notes
    -----
    The candidate is read off the last prediction as a function of a uniform shift of the field
    (:func:`shift_fractions`): the offset nearest 0 (a plan on the task's own target costs
    least) whose shifted share reaches ``aim``, or, where none does, the one of the highest share.
    Once a round meets the requirement, the least costly offset lies between the met offset
    nearest 0 and the missed offset nearest it on the way to 0: the candidate is kept strictly
    inside that bracket (its midpoint where the candidate falls outside); a round that misses
    steps at least ``tol`` on. The rounds stop when
    the first round meets the requirement, when the bracket or the step is narrower than
    ``tol`` or the candidate was tried already, and, while no round meets it, when the last
    round's share is no higher than the one before (the prediction stopped improving).
    """
    cur = rounds[-1]
    met = [r.offset for r in rounds if r.meets]
    if rounds[0].meets:
        return None
    if not met and len(rounds) >= 2 and cur.probability <= rounds[-2].probability:
        return None
    d = np.linspace(-last.band, last.band, 4001)
    share = shift_fractions(last, d)
    offsets = cur.offset + d
    ok = share >= aim
    pool = offsets[ok] if ok.any() else offsets[share == share.max()]
    nxt = float(pool[np.argmin(np.abs(pool))])
    if not cur.meets and abs(nxt - cur.offset) < tol:
        # the shift says "almost there": a step of tol at least (a smaller one is not worth a round)
        way = np.sign(nxt - cur.offset) or np.sign(cur.offset) or 1.0
        nxt = cur.offset + tol * way
    if met:
        a = min(met, key=abs)
        missed = [r.offset for r in rounds if not r.meets and r.offset * a >= 0 and abs(r.offset) < abs(a)]
        b = max(missed, key=abs)     # round 0 (offset 0) missed, so there is one
        if abs(a - b) < tol:
            return None
        if not min(a, b) < nxt < max(a, b):
            nxt = 0.5 * (a + b)
    if min(abs(nxt - r.offset) for r in rounds) < tol:
        return None
    return nxt
