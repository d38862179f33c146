"""The belief-space objective of the optimize stage, batched over candidate controls.

:func:`make_evaluator` turns an EnKF (:func:`soc_cli.numerics.planning.enkf.propagate`) and a task cost
into the batched function the optimizers call: costs (or the residual vectors whose squared
norm is the cost) of many candidate control sequences at once, chunked to a batch budget.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from typing import Any, Callable

import numpy as np

from . import enkf
from .. import buffers, jit, threads
from ..cost import TaskCost
from ..linear import square_root

__all__ = ["make_evaluator", "scaled_differences", "cost_residuals", "release_residuals", "belief_state_cost", "belief_input_cost", "control_residuals",
           "performance_residuals", "BeliefProblem"]

Evaluator = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, int]]


def make_evaluator(model, cost: TaskCost, noise: enkf.EnsembleNoise, x0: np.ndarray, max_rollouts: int,
                   residuals: bool = False, keep: Callable[[np.ndarray, enkf.BeliefRollout], None] | None = None
                   ) -> Evaluator:
    """``(U (C, N, n_u), start (C,)) -> (cost (C,), model_steps)``, chunked over candidates.

    With ``residuals=True`` it returns the residual vectors ``(C, n_r)`` whose squared norm is
    the cost (:func:`cost_residuals`) instead. Every chunk carries candidate 0 along (its
    prefix is what the others copy), so a chunk of ``c`` candidates runs ``c + 1`` belief
    rollouts of ``m + 1`` trajectories each. ``keep``: called ``keep(U, rollout)`` after a run of
    one candidate, the rollout with its belief and noise-free trajectory
    (``propagate(..., keep_first=True)``).
    """
    per_candidate = noise.m + 1
    chunk = max(1, max_rollouts // per_candidate - 1)
    state_cost = belief_state_cost(cost, model.n_x)

    def run(U: np.ndarray, start: np.ndarray) -> tuple[np.ndarray, int]:
        first = keep is not None and U.shape[0] == 1
        res = enkf.propagate(model, U, x0, noise, state_cost, cost.control_term, start, keep_first=first,
                             keep_all=residuals, input_cost=belief_input_cost(cost, model, U))
        if first:
            keep(U[0], res)
        if not residuals:
            return res.cost, res.model_steps
        mu_0 = (x0 + noise.x0).mean(axis=0)
        return cost_residuals(cost, res.means, res.traces, U, model, mu_0), res.model_steps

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


def cost_residuals(cost: TaskCost, means: np.ndarray, traces: np.ndarray, U: np.ndarray, model=None,
                   mu_0: np.ndarray | None = None) -> np.ndarray:
    """Residuals ``r`` with ``||r||^2 = J``: ``(C, N n_x + N + N n_u [+ N n_z] [+ (N-1) n_u])``.

    ``sqrt(w_k q / n_x) (mu_k - target)``, ``sqrt(covariance_weight tr(Sigma_k) / n_x)`` and
    ``F' (u_k - u_ref)`` (``F F' = R``; ``sqrt(control_weight) u_k`` by default); then, where the
    task has them, ``sqrt(s_k) G' (z_k - r_k)`` (``G G' = W_z``, ``z_k = performance(mu_k, u_k)``,
    k < N; needs ``model`` and the initial mean ``mu_0``) and ``F_d' (u_k - u_{k-1})``, k >= 1.
    ``means (C, N, n_x)`` (k = 1..N), ``traces (C, N)``, ``U (C, N, n_u)``.
    """
    C, N, n_x = means.shape
    cov = np.sqrt(cost.covariance_weight * np.maximum(traces, 0.0) / n_x)
    parts = [cov, control_residuals(cost, U)]
    if cost.performance is not None:
        mu = np.concatenate([np.broadcast_to(mu_0, (C, 1, n_x)), means[:, :N - 1]], axis=1)
        Z = model.performance(mu.reshape(C * N, n_x), U.reshape(C * N, -1)).reshape(C, N, -1)
        parts.append(performance_residuals(cost, Z))
    if cost.rate_weight is not None:
        parts.append(((U[:, 1:] - U[:, :-1]) @ square_root(cost.rate_weight)).reshape(C, -1))
    out = _RESIDUALS.empty((C, N * n_x + sum(p.shape[1] for p in parts)))   # written whole below
    scale = np.sqrt(cost.weights[1:] / n_x)
    state = out[:, :N * n_x].reshape(C, N, n_x)
    if cost.state_weight is None and jit.enabled() and means.flags.c_contiguous:
        # numpy's scale_k * (mu - target) in one compiled pass per candidate and time, straight
        # into the residual vector (on threads by states: the same operations, so the same bits)
        target = np.ascontiguousarray(cost.target, dtype=np.float64)
        kernel = jit.compiled(_state_residuals_kernel)
        threads.over_ranges(lambda lo, hi: kernel(means, target, scale, state, lo, hi), n_x, C * N)
    elif cost.state_weight is None:
        np.multiply(scale[None, :, None], means - cost.target, out=state)
    else:
        np.multiply(scale[None, :, None] * np.sqrt(cost.state_weight), means - cost.target, out=state)
    lo = N * n_x
    for part in parts:
        out[:, lo:lo + part.shape[1]] = part
        lo += part.shape[1]
    return out


# The residual vectors (~1 GB per candidate at 10^6 states): a least-squares loop holds its
# current one and a trial's, and hands the older back (buffers.py: lasting); let go by
# release_residuals when the loop ends, or with the stage's lasting arrays
_RESIDUALS = buffers.Recycler(keep=2, lasting=True)


def release_residuals() -> None:
    """Let go of the free residual vectors and belief means kept for the next residual (a loop
    over residuals that has ended: what follows it should not hold their GBs)."""
    _RESIDUALS.release()
    enkf.release_means()


def _state_residuals_kernel(means, target, scale, out, i0, i1):  # pragma: no cover - compiled by numba
    # loops over 1-D views with one index from 0: LLVM vectorizes them (not 3-D indices)
    C, N, n = means.shape
    w = i1 - i0
    t = target[i0:i1]
    for c in range(C):
        for k in range(N):
            s = scale[k]
            mu = means[c, k, i0:i1]
            o = out[c, k, i0:i1]
            for i in range(w):
                o[i] = s * (mu[i] - t[i])


def control_residuals(cost: TaskCost, U: np.ndarray) -> np.ndarray:
    """``F' (u_k - u_ref)`` with ``F F' = R`` (``sqrt(control_weight) u_k`` by default), ``(C, N n_u)``."""
    C = U.shape[0]
    if cost.control_matrix is None and cost.control_reference is None:
        return np.sqrt(cost.control_weight) * U.reshape(C, -1)
    D = U if cost.control_reference is None else U - cost.control_reference
    if cost.control_matrix is None:
        return np.sqrt(cost.control_weight) * D.reshape(C, -1)
    return (D @ square_root(cost.control_matrix)).reshape(C, -1)


def performance_residuals(cost: TaskCost, Z: np.ndarray) -> np.ndarray:
    """``sqrt(s_k) G' (z_k - r_k)`` (``G G' = W_z``) of ``Z (C, N, n_z)``, k < N -> ``(C, N n_z)``."""
    p = cost.performance
    C, N = Z.shape[:2]
    return (np.sqrt(cost.w[:N])[None, :, None] * ((Z - p.target[None]) @ square_root(p.weight))).reshape(C, -1)


def scaled_differences(X: np.ndarray, x_ref: np.ndarray, scale: np.ndarray, root_q: np.ndarray | None,
                       out: np.ndarray) -> None:
    """``out[p] = (X[p] - x_ref) * scale[p]`` (then ``* root_q``, where given) for ``X, out (a, n_x)``.

    numpy's ``(X - x_ref) * scale[:, None]`` (``*= root_q``) without its temporaries: one
    compiled sweep where numba runs (:func:`soc_cli.numerics.jit.enabled`), the same operations
    in the same order (no fastmath), so the same bits; numpy into ``out`` otherwise.
    """
    if jit.enabled() and X.flags.c_contiguous and out.flags.c_contiguous:
        q = _NO_WEIGHT if root_q is None else np.ascontiguousarray(root_q, dtype=np.float64)
        jit.compiled(_differences_kernel)(X, np.ascontiguousarray(x_ref, dtype=np.float64),
                                          np.ascontiguousarray(scale, dtype=np.float64), q, root_q is not None, out)
        return
    np.subtract(X, x_ref, out=out)
    np.multiply(out, scale[:, None], out=out)
    if root_q is not None:
        np.multiply(out, root_q, out=out)


_NO_WEIGHT = np.zeros(0)


def _differences_kernel(X, x_ref, scale, root_q, weighted, out):  # pragma: no cover - compiled by numba
    # loops over 1-D views with one index from 0: LLVM vectorizes them (not 2-D indices)
    a, n = out.shape
    for p in range(a):
        s = scale[p]
        x = X[p]
        o = out[p]
        if weighted:
            for i in range(n):
                o[i] = ((x[i] - x_ref[i]) * s) * root_q[i]
        else:
            for i in range(n):
                o[i] = (x[i] - x_ref[i]) * s


def _join(blocks: list[np.ndarray], n: int, max_rows: int) -> list[np.ndarray]:
    """``blocks`` (row blocks of at most ``max_rows``, all full but the last) with ``n`` copies of
    the reference row ``blocks[0][0]`` appended, in the blocks :func:`soc_cli.numerics.batching.in_row_blocks` would
    cut from the whole."""
    blocks = list(blocks)
    row = blocks[0][0]
    room = max_rows - blocks[-1].shape[0]
    if room > 0:
        take = min(room, n)
        last = blocks[-1]
        grown = buffers.fresh((last.shape[0] + take, row.size))     # (faulted on the threads: buffers.py)
        grown[:last.shape[0]] = last
        grown[last.shape[0]:] = row
        blocks[-1] = grown
        n -= take
    while n > 0:
        take = min(max_rows, n)
        block = buffers.fresh((take, row.size))
        block[:] = row
        blocks.append(block)
        n -= take
    return blocks


class _Overlap:
    """One job at a time on a second thread, each started after the previous one ended (so jobs
    that add into the same arrays add in the order they were given): the caller's next model
    step runs meanwhile. Inline (no thread) for small jobs (``size`` below :data:`OVERLAP_SIZE`)
    or on a single CPU."""

    def __init__(self, size: int) -> None:
        self._pool = None
        if size >= OVERLAP_SIZE and _cpus() > 1:
            self._pool = ThreadPoolExecutor(1, thread_name_prefix="soc-normal-equations")
        self._pending = None

    def run(self, fn: Callable[..., None], *args: Any) -> None:
        if self._pool is None:
            fn(*args)
            return
        self.wait()
        self._pending = self._pool.submit(fn, *args)

    def wait(self) -> None:
        if self._pending is not None:
            pending, self._pending = self._pending, None
            pending.result()

    def __enter__(self) -> "_Overlap":
        return self

    def __exit__(self, *exc: Any) -> None:
        try:
            if exc[0] is None:
                self.wait()
        finally:
            if self._pool is not None:
                self._pool.shutdown(wait=True)


def _cpus() -> int:
    """The CPUs this process may run on (all of them where the OS does not say)."""
    affinity = getattr(os, "sched_getaffinity", None)
    return len(affinity(0)) if affinity is not None else (os.cpu_count() or 1)


# The largest belief (mean, std and noise-free trajectory of one candidate, 3 (N + 1) n_x
# numbers) a residual keeps for the stage's final propagation: heat2d_100's 29 MB (a sixth of
# its optimize's model steps saved), not 10^6 states' 2.9 GB
KEEP_BYTES = 64 * 2**20


# Rows x states of the normal equations' differences from which their products overlap the
# model's steps (heat2d_100: 117 x 10^4; the paper's heat1d: 117 x 100 runs inline).
OVERLAP_SIZE = 10**5


def belief_input_cost(cost: TaskCost, model, U: np.ndarray) -> enkf.StageCost | None:
    """The task's terms on the pairs ``(mu_k, u_k)`` of candidates ``U (C, N, n_u)``: the
    performance outputs ``s_k (z_k - r_k)' W_z (z_k - r_k)``, ``z_k = performance(mu_k, u_k)``,
    and the rate weight on ``u_k - u_{k-1}`` (k >= 1); None without either (the default task)."""
    if cost.performance is None and cost.rate_weight is None:
        return None

    def input_cost(k: int, mu: np.ndarray, u: np.ndarray) -> np.ndarray:
        out = np.zeros(u.shape[0])
        if cost.performance is not None:
            out += cost.performance_term(k, model.performance(mu, u))
        if cost.rate_weight is not None and k > 0:
            out += cost.rate_term(u, U[:u.shape[0], k - 1])
        return out

    return input_cost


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
    remember: bool = False
    _kept: dict = field(default_factory=dict, compare=False, repr=False)

    def evaluator(self, residuals: bool = False, keep: Callable[[np.ndarray, enkf.BeliefRollout], None] | None = None
                  ) -> Evaluator:
        """The batched cost (or residual) function of candidate controls (:func:`make_evaluator`)."""
        return make_evaluator(self.model, self.cost, self.noise, self.x0, self.max_rollouts, residuals, keep)

    def residual(self, U: np.ndarray) -> tuple[np.ndarray, int]:
        """Residuals ``r (N n_x + N + N n_u,)`` of one control sequence ``U (N, n_u)`` by the
        exact EnKF, and the model steps it took.

        With ``remember`` (a deterministic model) and a belief small enough to keep
        (:data:`KEEP_BYTES`), the rollout of the lowest cost so far is kept, and that of the
        latest call: :meth:`kept` hands it to the stage, whose final propagation of the optimum
        it is (the optimizers end on their best accepted point, a residual already run).
        """
        N, n_x = U.shape[0], self.x0.shape[0]
        keep = self._keep if self.remember and 3 * (N + 1) * n_x * 8 <= KEEP_BYTES else None
        r, steps = self.evaluator(residuals=True, keep=keep)(U[None], np.zeros(1, dtype=int))
        return r[0], steps

    def _keep(self, U: np.ndarray, rollout: enkf.BeliefRollout) -> None:
        # not its means and traces: the residuals' recycled arrays, free again for the next one
        entry = (U.copy(), replace(rollout, means=None, traces=None))
        best = self._kept.get("best")
        # a lower cost, or any over a best that is not finite (a NaN cost never displaces one)
        if best is None or rollout.cost[0] < best[1].cost[0] or not np.isfinite(best[1].cost[0]):
            self._kept["best"] = entry
        self._kept["latest"] = entry

    def kept(self, U: np.ndarray) -> enkf.BeliefRollout | None:
        """The rollout of ``U (N, n_u)`` that :meth:`residual` kept (the same bits as
        ``propagate(model, U[None], x0, noise, ..., keep_first=True)`` with the task's costs), or
        None; every kept rollout is let go."""
        found = None
        for V, rollout in self._kept.values():
            if V.dtype == U.dtype and V.shape == U.shape and V.tobytes() == np.ascontiguousarray(U).tobytes():
                found = rollout
        self._kept.clear()
        return found

    def nominal_normal_equations(self, U: np.ndarray, start: np.ndarray, step: np.ndarray,
                                 r_state: np.ndarray, r_perf: np.ndarray | None = None
                                 ) -> tuple[np.ndarray, np.ndarray, int]:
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
        r_state : (N, n_x) state residuals ``sqrt(w_k q / n_x) (mu_k - target)``, k = 1..N
        r_perf : (N, n_z) performance residuals ``sqrt(s_k) G' (z_k - r_k)``, k = 0..N-1, where the
            task has performance outputs (their Jacobian from the same noise-free rollouts)

        Returns
        -------
        JtJ (P, P), Jtr (P,), model_steps
        """
        C, N, n_u = U.shape
        P = C - 1
        n_x = self.x0.shape[0]
        root_w = np.sqrt(self.cost.weights[1:] / n_x)
        root_q = None if self.cost.state_weight is None else np.sqrt(self.cost.state_weight)
        perf = self.cost.performance
        if perf is not None:
            G = square_root(perf.weight)
            root_s = np.sqrt(self.cost.w[:N])
        # The active rows in blocks of at most max_rollouts (in_row_blocks' blocks): each block
        # the model's own result, never copied into one array (at 10^6 states that copy was a
        # third of the time outside the model)
        blocks = [self.x0[None].copy()]
        D = np.empty((P, n_x))           # the scaled differences, one buffer for every step
        JtJ = np.zeros((P, P))
        Jtr = np.zeros(P)
        steps = 0
        active = 1

        def accumulate(blocks: list[np.ndarray], scale: np.ndarray, r: np.ndarray, a: int) -> None:
            ref, lo = blocks[0][0], 0            # rows lo.. of the blocks are perturbed rows lo - 1..
            for block in blocks:
                rows = block[1:] if lo == 0 else block
                p = max(lo - 1, 0)
                scaled_differences(rows, ref, scale[p:p + rows.shape[0]], root_q, D[p:p + rows.shape[0]])
                lo += block.shape[0]
            Da = D[:a]
            JtJ[:a, :a] += Da @ Da.T
            Jtr[:a] += Da @ r

        # Step k's products (a SYRK of P^2 n_x flops at the last steps, a third of the model's
        # own time at heat2d's 10^4 states) run on a second thread while the model takes step
        # k + 1: one job at a time, in step order, so the sums are the same bits.
        with _Overlap(P * n_x) as overlap:
            for k in range(N):
                joining = int(np.searchsorted(start, k, side="right"))
                if joining > active:
                    blocks = _join(blocks, joining - active, self.max_rollouts)
                    active = joining
                if perf is not None and active > 1:
                    overlap.wait()           # JtJ's additions in step order
                    # z_k = performance(x_k, u_k) before the step: its rows differ through x and u
                    X = blocks[0] if len(blocks) == 1 else np.concatenate(blocks)
                    Z = self.model.performance(X, U[:active, k])
                    Dz = ((Z[1:] - Z[0]) @ G) * (root_s[k] / step[:active - 1, None])
                    JtJ[:active - 1, :active - 1] += Dz @ Dz.T
                    Jtr[:active - 1] += Dz @ r_perf[k]
                stepped, lo = [], 0
                for block in blocks:
                    stepped.append(self.model.step(block, U[lo:lo + block.shape[0], k], k))
                    lo += block.shape[0]
                blocks = stepped
                steps += active
                a = active - 1                   # perturbed rows that differ from the reference
                # a time of weight 0 adds (0 x finite) products: zeros, which leave every sum's
                # bits as they are (x + 0 = x; +0 + -0 = +0, and the sums start at +0)
                if a and root_w[k] != 0:
                    overlap.run(accumulate, blocks, root_w[k] / step[:a], r_state[k], a)
        blocks = stepped = None
        buffers.release()            # the model's last outputs, free now (buffers.py)
        return JtJ, Jtr, steps

