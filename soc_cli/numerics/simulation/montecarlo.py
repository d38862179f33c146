"""Monte Carlo closed-loop runs on the true nonlinear black box (paper Algorithm 3).

Every run draws its own noise from its own child of the seed (``SeedSequence.spawn``), so a
run's noise does not depend on the batch it is simulated in, and every controller meets the
same noise realizations (a paired comparison). Runs are batched; statistics over runs are
accumulated in fixed blocks of runs in run order, so every array is bit-identical whatever the
batch size (a multiple of the block).

With an executor the runs are cut into chunks of whole blocks (so every run keeps its position
within the LQG's BLAS tiles, :data:`~soc_cli.numerics.batching.TILE`), each chunk simulated by a worker with its own
copy of the controller; a chunk returns its block sums one by one, and this process adds them
in block order — the very additions of an in-process run, so the statistics are the same bits.
The controllers' ``report()`` totals of the chunks are merged by :func:`merge_reports`.

Controllers act on deviations from the nominal: ``u_k = u_nominal_k + du_k``,
``dy_k = y_k - observe(x_nominal_k)``; process noise ``w ~ N(0, W)`` is added to the control
before ``step`` (for a model with disturbance channels it is ``step``'s own ``w``, ``(R, n_w)``),
measurement noise ``v ~ N(0, V)`` to the output of ``observe``. The initial states are
``x0 + Sigma_0^{1/2} z`` for a diagonal ``Sigma_0``, ``x0 + F xi`` (``xi ~ N(0, I_r)``) for a factor.

With actuator bounds (saturation), the applied command is ``clip(u_nominal_k + du_k)``; the
process noise still enters after it (a disturbance, not a command), the cost is charged on the
applied command, and the controller is told the applied deviation ``clip(...) - u_nominal_k``.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field, replace

import numpy as np

from .. import buffers
from ..batching import TILE
from ...errors import NumericalError
from ..cost import bound_arrays
from ..linear import Nominal, NoiseModel
from .kernels import step_statistics

__all__ = ["RunNoise", "RunPlan", "MonteCarloStats", "MonteCarloCase", "simulate", "merge_reports", "BLOCK", "COST_PARTS"]

# The columns of MonteCarloStats.cost_parts: each run's realized cost split into the state term
# (at t_k, k >= 1) and the control term (of u_k), before and within the hold window; u_k counts
# as in the hold when t_k is. Their sum is the run's cost up to rounding.
COST_PARTS = ("state_transient", "state_hold", "control_transient", "control_hold")
# A move counts as above the task's rate limit when it exceeds it by more than this share of it
# (mpc holds the limit up to its dual's regularization, a relative 1e-9).
RATE_SLACK = 1e-6

BLOCK = 50  # runs per statistics block (batch sizes are rounded to a multiple of it)
assert BLOCK % TILE == 0, "batches must keep every run's position within the LQG's BLAS tiles"


@dataclass(frozen=True)
class RunNoise:
    """Noise of the runs ``[lo, hi)``: ``x0 (R, n_x)``, ``w (N, R, n_u)`` (or ``(N, R, n_w)``, a
    model's disturbance), ``v (N+1, R, n_y)``."""

    x0: np.ndarray
    w: np.ndarray
    v: np.ndarray

    @classmethod
    def draw(cls, seed: int, lo: int, hi: int, total: int, N: int, initial_std: np.ndarray,
             W_sqrt: np.ndarray, V_sqrt: np.ndarray, initial_factor: np.ndarray | None = None) -> "RunNoise":
        """Each run's draws from its own child of the seed: ``w``, ``v``, then the initial
        deviation, ``initial_std * z`` (z ~ N(0, I_{n_x})) or ``initial_factor @ xi`` (xi ~
        N(0, I_r)) for a factor ``F (n_x, r)`` (into a new array faulted in on the threads:
        0.4 GB a batch at 10^6 states, buffers.zeros).

        Child ``i`` is ``SeedSequence(seed).spawn(total)[i]``, made directly (the seed's
        entropy, spawn key ``(i,)``): ``hi - lo`` children per batch, not ``total``."""
        root = np.random.SeedSequence(seed)
        children = [np.random.SeedSequence(root.entropy, spawn_key=root.spawn_key + (i,), pool_size=root.pool_size)
                    for i in range(lo, hi)]
        n_x, n_u, n_y = initial_std.shape[0], W_sqrt.shape[0], V_sqrt.shape[0]
        R = hi - lo
        w = np.empty((N, R, n_u))
        v = np.empty((N + 1, R, n_y))
        F = initial_factor
        draw_x0 = bool(np.any(initial_std > 0)) if F is None else bool(np.any(F != 0))
        x0 = buffers.zeros((R, n_x))
        for r, child in enumerate(children):
            g = np.random.default_rng(child)
            w[:, r] = g.standard_normal((N, n_u)) @ W_sqrt.T
            v[:, r] = g.standard_normal((N + 1, n_y)) @ V_sqrt.T
            if draw_x0:
                x0[r] = g.standard_normal(n_x) * initial_std if F is None else F @ g.standard_normal(F.shape[1])
        return cls(x0, w, v)


@dataclass(frozen=True)
class RunPlan:
    """Which runs :func:`simulate` makes.

    Attributes
    ----------
    runs, seed : int
        Run ``i`` draws its noise from child ``i`` of ``SeedSequence(seed)``.
    batch : int
        Runs per batch (rounded down to a multiple of :data:`BLOCK`, at least one block).
    bounds : ``(lower, upper)``, each (n_u,) or None, or None
        The bounds the applied command is clipped to (saturation); None applies every command
        as it is.
    """

    runs: int
    seed: int
    batch: int
    bounds: tuple[np.ndarray | None, np.ndarray | None] | None = None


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
    cost_parts : (runs, 4) or None, each run's cost split as :data:`COST_PARTS`
    in_band_count : (N+1,) int or None, per step the runs whose every state is within
        ``target +/- band`` (None without a band); the transient steps too
    constraint_violation_fraction : float or None
        Share of the run-steps where the task's performance-output bounds hold that have a bound
        violated (None without output bounds).
    tracking_rms_error : float or None
        Root mean square over runs, steps ``k < N`` and outputs of ``z_k - r_k`` (None unless the
        task is stated on the performance outputs).
    rate_violation_fraction : float or None
        Share of the run-steps ``k >= 1`` with an applied move ``|u_k - u_{k-1}|`` above the
        task's rate limit by more than :data:`RATE_SLACK` of it (None without a rate limit).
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
    cost_parts: np.ndarray | None = None
    in_band_count: np.ndarray | None = None
    constraint_violation_fraction: float | None = None
    tracking_rms_error: float | None = None
    rate_violation_fraction: float | None = None

    @property
    def cost_parts_mean(self) -> dict[str, float] | None:
        """The mean over runs of each part of the cost (:data:`COST_PARTS`)."""
        if self.cost_parts is None:
            return None
        return {name: float(v) for name, v in zip(COST_PARTS, self.cost_parts.mean(axis=0))}

    @property
    def rms_error(self) -> float:
        return float(np.sqrt(self.sq_error_sum / (self.cost.size * self.error_mean.size)))

    @property
    def saturated_fraction(self) -> float:
        """Share of run x step x input commands clipped to the bounds."""
        return float(self.saturated.sum() / (self.cost.size * self.saturated.size))


@dataclass(frozen=True)
class MonteCarloCase:
    """What every run of one controller shares (sent once to each worker): the controller (not
    yet reset), the nominal, the cost, the noise and the batch size; see :func:`simulate`."""

    controller: object
    x_nom: np.ndarray
    u_nom: np.ndarray
    y_nom: np.ndarray
    cost: object
    runs: int
    seed: int
    initial_std: np.ndarray
    W_sqrt: np.ndarray
    V_sqrt: np.ndarray
    batch: int
    bounds: tuple[np.ndarray | None, np.ndarray | None] | None
    initial_factor: np.ndarray | None = None   # F (n_x, r) of Sigma_0 = F F', or None (diagonal)
    disturbance: bool = False                  # w is step's own (the model's n_w channels)


# A controller's state-sized results (its sums over runs, its first run's errors), handed to the
# next controller once the first's are spilled and dropped (buffers.py: lasting)
_RESULTS = buffers.Recycler(keep=3, lasting=True)


class _Sums:
    """Sums over runs of a per-run array and of its square at each time ``(T, d)``, block after
    block of :data:`BLOCK` runs in run order (in place, as the runs are simulated)."""

    def __init__(self, T: int, d: int, recycler: buffers.Recycler | None = None) -> None:
        self.total = np.zeros((T, d)) if recycler is None else recycler.zeros((T, d))
        self.squares = np.zeros((T, d)) if recycler is None else recycler.zeros((T, d))

    def add(self, k: int, e: np.ndarray, block: int) -> None:
        for b in range(0, e.shape[0], BLOCK):
            blk = e[b:b + BLOCK]
            self.total[k] += blk.sum(axis=0)
            self.squares[k] += (blk * blk).sum(axis=0)

    def rows(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The sums at time ``k``, for the sweep to add a batch's block sums into, block after
        block (kernels.py ``into``: the additions :meth:`add` makes)."""
        return self.total[k], self.squares[k]

    def merge(self, blocks: "_BlockSums") -> None:
        """Add a chunk's block sums in block order: the same additions as :meth:`add` makes."""
        for j in range(blocks.total.shape[0]):
            self.total += blocks.total[j]
            self.squares += blocks.squares[j]


class _BlockSums:
    """The block sums of a chunk of runs, each block kept apart ``(blocks, T, d)``, for the main
    process to add into its :class:`_Sums` in block order (the additions of one in-process run)."""

    def __init__(self, blocks: int, T: int, d: int, first_block: int) -> None:
        self.total = np.zeros((blocks, T, d))
        self.squares = np.zeros((blocks, T, d))
        self.first = first_block

    def add(self, k: int, e: np.ndarray, block: int) -> None:
        for j, b in enumerate(range(0, e.shape[0], BLOCK)):
            blk = e[b:b + BLOCK]
            self.total[block - self.first + j, k] = blk.sum(axis=0)
            self.squares[block - self.first + j, k] = (blk * blk).sum(axis=0)

    def add_blocks(self, k: int, total: np.ndarray, squares: np.ndarray, block: int) -> None:
        self.total[block - self.first:block - self.first + total.shape[0], k] = total
        self.squares[block - self.first:block - self.first + total.shape[0], k] = squares

    def rows(self, k: int) -> None:
        """None: the blocks are kept apart here (the sweep returns them, :meth:`add_blocks`)."""
        return None


# Relative distance to a bound within which a clipped command counts as on it, not beyond it
# (u_nom + (b - u_nom) lands up to an ulp or so past b).
_ON_BOUND = 8 * np.finfo(float).eps


@dataclass
class _Chunk:
    """What a span of runs gives: per-run results, counts, and (from a worker) their sums."""

    cost: np.ndarray
    in_band: np.ndarray | None
    first: np.ndarray | None
    saturated: np.ndarray
    steps: int
    report: dict
    errors: _BlockSums | None = None
    controls: _BlockSums | None = None
    parts: np.ndarray | None = None          # (runs, 4), COST_PARTS
    band_count: np.ndarray | None = None     # (N+1,) int
    violations: int = 0          # run-steps with an output bound violated
    bounded: int = 0             # run-steps where the output bounds hold
    tracking: float = 0.0        # sum of (z_k - r_k)^2 over run-steps and outputs
    rate_violations: int = 0     # run-steps k >= 1 with a move above the rate limit


class _Watch:
    """The first non-finite value of a batch, named by run and step (a NumericalError)."""

    def __init__(self, start: int, runs: int, dt: float | None) -> None:
        self.start, self.runs, self.dt = start, runs, dt

    def _at(self, r: int, k: int) -> str:
        t = "" if self.dt is None else f", t = {k * self.dt:g} s"
        return f"run {self.start + r} (of runs 0-{self.runs - 1}) at step k = {k}{t}"

    def command(self, u: np.ndarray, k: int) -> None:
        bad = ~np.isfinite(u).all(axis=1)
        if bad.any():
            r = int(np.argmax(bad))
            raise NumericalError(f"{self._at(r, k)}: the controller's command is not finite "
                                 "(its gains or its estimate blew up)")

    def step(self, model, x: np.ndarray, u: np.ndarray, k: int, err: Exception,
             w: np.ndarray | None = None) -> None:
        """After ``model.step`` refused a batch: find its first run that fails alone (re-stepped
        row by row, only on this failure path) and name it."""
        for r in range(x.shape[0]):
            try:
                if w is None:
                    model.step(x[r:r + 1], u[r:r + 1], k)
                else:
                    model.step(x[r:r + 1], u[r:r + 1], k, w[r:r + 1])
            except NumericalError:
                raise NumericalError(f"{self._at(r, k + 1)}: {err}") from None
        raise err

    def cost(self, J: np.ndarray, x: np.ndarray, k: int) -> None:
        if not np.isfinite(J).all():
            r = int(np.argmax(~np.isfinite(J)))
            size = float(np.max(np.abs(x[r]))) if np.isfinite(x[r]).all() else float("inf")
            raise NumericalError(
                f"{self._at(r, k)}: the realized cost is not finite (the state reached |x| = {size:.3g}): "
                "the run diverged; try control bounds, smaller noise, or drop this controller")


def simulate(model, controller, nominal: Nominal, cost, noise: NoiseModel, plan: RunPlan, progress=None,
             executor=None) -> MonteCarloStats:
    """Monte Carlo runs of one controller on the black box.

    Parameters
    ----------
    model : black box (``step``, ``observe``)
    controller : a :class:`soc_cli.numerics.control.controllers.Controller` (``reset``, ``control``, ``update``);
        one that steps the black box itself gives ``with_model(model)``, a copy stepping another
        model (``None``: none, to be sent to a worker, which attaches its own)
    nominal : Nominal
        The noise-free nominal, with its states ``x (N+1, n_x)``.
    cost : TaskCost (``state_term``, ``control_term``, ``band``, ``hold``, ``target``)
    noise : NoiseModel
        The runs' initial spread (``initial_std``) and noise (``W_sqrt``, ``V_sqrt``).
    plan : RunPlan
        How many runs, their seed, their batch and the bounds the commands are clipped to.
    progress : callable ``(runs_done)`` or None
    executor : an executor (``soc_cli.executors``: ``split``, ``map``) or None (this process)
        The runs are cut into chunks of whole blocks, simulated where the executor puts them,
        each with its own copy of the controller; their block sums are added here in block
        order, so every array is the one this process alone gives.
    """
    x_nom, u_nom, y_nom = nominal.states, nominal.u, nominal.y
    runs, seed, batch, bounds = plan.runs, plan.seed, plan.batch, plan.bounds
    N, n_u = u_nom.shape
    n_x = x_nom.shape[1]
    case = MonteCarloCase(controller, x_nom, u_nom, y_nom, cost, runs, seed, noise.initial_std, noise.W_sqrt,
                          noise.V_sqrt, max(BLOCK, (batch // BLOCK) * BLOCK), bounds,
                          initial_factor=noise.initial_factor, disturbance=noise.disturbance)
    errors, controls = _Sums(N + 1, n_x, _RESULTS), _Sums(N, n_u)
    spans = [(0, runs)] if executor is None else executor.split(
        runs, steps=N, multiple=BLOCK, item_bytes=16 * (N + 1) * n_x // BLOCK)
    if len(spans) == 1:
        chunks = [_simulate_runs(model, case, controller, 0, runs, errors, controls, progress)]
        report = getattr(controller, "report", None)
        extras = dict(report()) if report is not None else {}
    else:
        shipped = controller.with_model(None) if hasattr(controller, "with_model") else controller
        finished = [0]

        def done(i: int) -> None:
            finished[0] += spans[i][1] - spans[i][0]
            if progress is not None:
                progress(finished[0])

        chunks = []
        for chunk in executor.map(_simulate_chunk, spans, shared=replace(case, controller=shipped), done=done):
            errors.merge(chunk.errors)
            controls.merge(chunk.controls)
            chunk.errors = chunk.controls = None
            chunks.append(chunk)
        extras = merge_reports([c.report for c in chunks])
    cost_all = np.concatenate([c.cost for c in chunks])
    band_all = None if cost.band is None else np.concatenate([c.in_band for c in chunks])
    sq_error_sum = float(errors.squares.sum())
    mean, std = _mean_std(errors.total, errors.squares, runs)      # in place: errors is spent
    u_mean, u_std = _mean_std(controls.total, controls.squares, runs)
    bounded = sum(c.bounded for c in chunks)
    violation = None if not bounded else sum(c.violations for c in chunks) / bounded
    rate_violation = None
    if cost.rate_limit is not None and N > 1:
        rate_violation = sum(c.rate_violations for c in chunks) / (runs * (N - 1))
    tracking = None
    if cost.on_performance:
        tracking = float(np.sqrt(sum(c.tracking for c in chunks) / (runs * N * cost.performance.n_z)))
    return MonteCarloStats(cost_all, band_all, mean, std, sq_error_sum, chunks[0].first, u_mean,
                           u_std, sum(c.saturated for c in chunks), sum(c.steps for c in chunks), extras,
                           cost_parts=np.concatenate([c.parts for c in chunks]),
                           in_band_count=None if cost.band is None else sum(c.band_count for c in chunks),
                           constraint_violation_fraction=violation, tracking_rms_error=tracking,
                           rate_violation_fraction=rate_violation)


def merge_reports(reports: list[dict]) -> dict:
    """Controllers' ``report()`` totals of chunks of runs: summed, keys ending ``_max`` by maximum."""
    out: dict = {}
    for rep in reports:
        for key, value in rep.items():
            if key not in out:
                out[key] = value
            else:
                out[key] = max(out[key], value) if key.endswith("_max") else out[key] + value
    return out


def _simulate_chunk(model, case: MonteCarloCase, span: tuple[int, int]) -> _Chunk:
    """A worker's task: the runs ``span = (lo, hi)`` with its own copy of the controller."""
    lo, hi = span
    controller = copy.deepcopy(case.controller)
    if hasattr(controller, "with_model"):
        controller = controller.with_model(model)
    N, n_u = case.u_nom.shape
    blocks = -(-(hi - lo) // BLOCK)
    errors = _BlockSums(blocks, N + 1, case.x_nom.shape[1], lo // BLOCK)
    controls = _BlockSums(blocks, N, n_u, lo // BLOCK)
    chunk = _simulate_runs(model, case, controller, lo, hi, errors, controls, None)
    report = getattr(controller, "report", None)
    chunk.report = dict(report()) if report is not None else {}
    chunk.errors, chunk.controls = errors, controls
    return chunk


def _simulate_runs(model, case: MonteCarloCase, controller, lo: int, hi: int, errors, controls,
                   progress) -> _Chunk:
    """The runs ``[lo, hi)`` (``lo`` a multiple of :data:`BLOCK`) in batches of ``case.batch``; their
    errors and applied controls summed into ``errors`` and ``controls`` block by block."""
    x_nom, u_nom, y_nom, cost = case.x_nom, case.u_nom, case.y_nom, case.cost
    N, n_u = u_nom.shape
    n_x = x_nom.shape[1]
    cost_all = np.empty(hi - lo)
    band_all = np.ones(hi - lo, dtype=bool) if cost.band is not None else None
    first = _RESULTS.empty((N + 1, n_x)) if lo == 0 else None     # every row written below
    saturated = np.zeros((N, n_u), dtype=np.int64)
    clip = case.bounds is not None and any(b is not None for b in case.bounds)
    lower, upper = bound_arrays(case.bounds, n_u)
    steps = 0
    parts_all = np.empty((hi - lo, len(COST_PARTS)))
    band_count = np.zeros(N + 1, dtype=np.int64) if cost.band is not None else None
    dt = getattr(model, "dt", None)
    # the task on the model's performance outputs z_k = performance(x_k, u_k), k < N: their cost,
    # their band (when the task is stated on them) and their bounds
    perf = cost.performance is not None
    z_band = band_all is not None and cost.on_performance
    rate = cost.rate_weight is not None
    limited = cost.rate_limit is not None
    violations = bounded = rate_violations = 0
    tracking = 0.0

    uniform = cost.state_weight is None     # every state weighed alike: the fused sweep (kernels.py)
    # ... which then also stands in for the checked model's finiteness test of each step's result
    deferred = uniform and callable(getattr(model, "confirm_finite", None))

    def state_ok(x: np.ndarray) -> np.ndarray:
        """(B,) bool: the task's states (its region's, where it weighs one) within the band."""
        return cost.state_in_band(x) if cost.state_weight is not None else _in_band(x, cost.target, cost.band)

    for start in range(lo, hi, case.batch):
        stop = min(hi, start + case.batch)
        R = stop - start
        block = start // BLOCK
        # the previous batch's state-sized arrays dropped before this batch's are made (at 10^6
        # states and 50 runs each is 0.4 GB)
        x = x_next = None
        buffers.release()            # and the model's recycled outputs they leave free (buffers.py)
        noise = RunNoise.draw(case.seed, start, stop, case.runs, N, case.initial_std, case.W_sqrt, case.V_sqrt,
                              case.initial_factor)
        # x_0 = nominal + deviation, made in the deviation's own array (no second 0.4 GB at 10^6)
        x = np.add(x_nom[0], noise.x0, out=noise.x0)
        noise_w, noise_v = noise.w, noise.v
        del noise                    # its x0 is x now
        controller.reset(R)
        if getattr(controller, "measures_initial", False):   # a filter that takes y_0 before u_0
            controller.observe_initial(model.observe(x) + noise_v[0] - y_nom[0])
        J = np.zeros(R)
        parts = np.zeros((R, len(COST_PARTS)))
        watch = _Watch(start, case.runs, dt)
        inside = np.ones(R, dtype=bool)
        if uniform:      # the band test and deviation sums of x_0 in the one sweep (its state term unused)
            into = errors.rows(0)    # the sums the sweep adds into (None: it returns its block sums)
            swept = step_statistics(x, x_nom[0], cost.target, cost.band, 0.0, BLOCK, into)
            if band_count is not None and not z_band:
                band_count[0] += int(swept.in_band.sum())
            if into is None:
                errors.add_blocks(0, swept.total, swept.squares, block)
            del swept
        else:
            if band_count is not None and not z_band:
                band_count[0] += int(state_ok(x).sum())
            errors.add(0, x - x_nom[0], block)
        if start == 0:
            first[0] = x[0] - x_nom[0]
        u_prev = None       # the command before u_k, for the rate weight (k >= 1)
        for k in range(N):
            du = controller.control(k)
            u = u_nom[k] + du
            if clip:
                applied = np.clip(u, lower, upper)
                hit = applied != u
                if hit.any():
                    # a command on its bound up to rounding (an MPC's move b - u_nom, added back
                    # to u_nom) is clipped, but it is no saturation
                    saturated[k] += (np.abs(u - applied) > _ON_BOUND * np.maximum(1.0, np.abs(applied))).sum(axis=0)
                    # only the clipped commands' deviations change: a run's bits must not depend
                    # on whether another run of its batch hit a bound
                    du = np.where(hit, applied - u_nom[k], du)
                    u = applied
            if perf:
                z = model.performance(x, u)
                with np.errstate(over="ignore", invalid="ignore"):
                    performance = cost.performance_term(k, z)
                    J += performance
                parts[:, 1 if cost.hold[k] else 0] += performance
                if cost.on_performance:
                    tracking += float(np.sum((z - cost.performance.target[k]) ** 2))
                if z_band:
                    ok = cost.performance_in_band(k, z)
                    band_count[k] += int(ok.sum())
                    if cost.hold[k]:
                        inside &= ok
                if cost.bounds_apply(k):
                    violations += int(cost.violated(z).sum())
                    bounded += R
            if rate and k > 0:
                with np.errstate(over="ignore", invalid="ignore"):
                    change = cost.rate_term(u, u_prev)
                    J += change
                parts[:, 3 if cost.hold[k] else 2] += change
            if limited and k > 0:
                rate_violations += int(cost.rate_violated(u, u_prev, RATE_SLACK * cost.rate_limit).sum())
            u_prev = u
            w = noise_w[k] if case.disturbance else None       # the model's own disturbance channels
            pushed = u if case.disturbance else u + noise_w[k]
            watch.command(pushed, k)
            try:
                if deferred:
                    # the state term, band test and deviation sums in one sweep (kernels.py;
                    # cost.state_term's bits) where the task weighs every state alike, first thing
                    # after the step: its state terms are the proof that the step's result is
                    # finite (CheckedModel.confirm_finite), so no pass of the model's check
                    x_next = model.step(x, pushed, k, finite_later=True) if w is None else \
                        model.step(x, pushed, k, w, finite_later=True)
                    swept = step_statistics(x_next, x_nom[k + 1], cost.target, cost.band, cost.weights[k + 1], BLOCK,
                                            errors.rows(k + 1))
                    model.confirm_finite(x_next, swept.state)
                else:
                    x_next = model.step(x, pushed, k) if w is None else model.step(x, pushed, k, w)
            except NumericalError as err:
                watch.step(model, x, pushed, k, err, w)
            x = x_next
            steps += R
            y = model.observe(x) + noise_v[k + 1]
            controller.update(k, du, y - y_nom[k + 1])
            # the sweep here for a model that tests its own results (no confirm_finite); a
            # region's or per-state weights: numpy's passes (below)
            if uniform and not deferred:
                swept = step_statistics(x, x_nom[k + 1], cost.target, cost.band, cost.weights[k + 1], BLOCK,
                                        errors.rows(k + 1))
            with np.errstate(over="ignore", invalid="ignore"):     # a diverged run is named just below
                control = cost.control_term(u)
                state = swept.state if uniform else cost.state_term(k + 1, x)
                J += control + state
            watch.cost(J, x, k + 1)
            parts[:, 3 if cost.hold[k] else 2] += control
            parts[:, 1 if cost.hold[k + 1] else 0] += state
            if band_count is not None and not z_band:
                ok = swept.in_band if uniform else state_ok(x)
                band_count[k + 1] += int(ok.sum())
                if cost.hold[k + 1]:
                    inside &= ok
            if uniform:
                if swept.total is not None:      # (else the sweep added them into errors.rows)
                    errors.add_blocks(k + 1, swept.total, swept.squares, block)
            else:
                errors.add(k + 1, x - x_nom[k + 1], block)
            controls.add(k, u, block)
            if start == 0:
                first[k + 1] = x[0] - x_nom[k + 1]
        cost_all[start - lo:stop - lo] = J
        parts_all[start - lo:stop - lo] = parts
        if band_all is not None:
            band_all[start - lo:stop - lo] = inside
        if progress is not None:
            progress(stop)
    return _Chunk(cost_all, band_all, first, saturated, steps, {}, parts=parts_all, band_count=band_count,
                  violations=violations, bounded=bounded, tracking=tracking, rate_violations=rate_violations)


def _in_band(x: np.ndarray, target: np.ndarray, band: float) -> np.ndarray:
    """``(B,)`` bool: every state of a run within ``target +/- band``, i.e. ``all(|x - target| <=
    band)`` exactly (NaN is outside), as two comparisons of the difference (``np.abs`` of a
    ``(B, n_x)`` temporary measured ~10x slower than these on the paper's batch)."""
    d = x - target
    return ((d <= band) & (d >= -band)).all(axis=1)


def _mean_std(total: np.ndarray, squares: np.ndarray, runs: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean and sample standard deviation over runs from the sums of values and squares
    ``(T, d)``, computed in place: ``total`` becomes the mean, ``squares`` the deviation.

    The arithmetic of ``mean = total / runs``, ``sqrt(max(squares / runs - mean**2, 0) * runs /
    (runs - 1))`` element by element, one row (time) at a time, so no temporary is larger than a
    row (at 10^6 states a whole ``(T, d)`` temporary is 0.5 GB per controller, and there were four).
    """
    mean = np.divide(total, runs, out=total)
    scale = runs / max(runs - 1, 1)
    for k in range(squares.shape[0]):
        var = np.divide(squares[k], runs, out=squares[k])
        var -= mean[k] ** 2
        np.maximum(var, 0.0, out=var)
        var *= scale
        np.sqrt(var, out=var)
    return mean, squares
