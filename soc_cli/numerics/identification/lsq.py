"""Generalized Markov parameters by least squares over random-input experiments (paper eq.
(gmarkov)), with their standard errors.

Each experiment ``i`` perturbs the nominal control by ``du^(i)`` (``+-eps`` of a pseudo-random
binary sequence, per time and channel) and records the output deviations ``dy^(i)`` from the
nominal. For each output time ``k`` the experiments are stacked into one linear regression,

    dy_k^(i) = c_k + sum_{l = l_lo}^{l_hi} h_{k, k-1-l} du_{k-1-l}^(i) + e_k^(i),   i = 1 .. M,

over the lags ``l = k - 1 - j`` from ``l_lo = max(0, k - T)`` to ``l_hi = min(L, k - 1)`` (the
window ``L = max_lag`` keeps the problem small: ``(L + 1) n_u + 1`` unknowns per output time
and output). The intercept ``c_k`` absorbs whatever is the same in every experiment: the mean
of a noise that is not zero-mean after the nonlinear model, a stochastic model's own offset,
or an initial deviation shared by every record. Everything else that is not explained by the
window's inputs (measurement noise, the response to process noise, the response to an unknown
initial deviation that differs between records, inputs at lags beyond ``L``) is the residual
``e``: independent across experiments and of the inputs (zero-mean random inputs are
uncorrelated with all of it), so the estimates are unbiased and their standard errors come
from the residuals, ``sigma_k,o^2 (Phi_k' Phi_k)^{-1}`` (diagonal), per output time and output.

The experiments enter only through sufficient statistics (:class:`Moments`): sums of the
inputs, outputs, the banded Gram matrix of the inputs (``|j1 - j2| <= L``) and the input-output
cross moments on the window. They are accumulated per fixed block of experiments and summed in
block order, so the results do not depend on how the blocks are cut into tasks or batches, and
memory is ``O(T (L+1) n_u (n_u + n_y))`` whatever ``M``. The normal equations are solved per
output time (Cholesky); a random binary design is well conditioned, ``Phi' Phi ~ M eps^2 I``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import LinAlgError, cho_factor, cho_solve

from soc_cli.errors import NumericalError

from .. import validation as check

__all__ = ["BLOCK", "Moments", "NoisyMarkov", "ExperimentDesign", "markov_lsq", "parameters_per_time",
           "random_experiments", "experiment_steps"]

# Experiments per block: the unit the statistics are summed in (and drawn from the generator in).
BLOCK = 64


@dataclass
class Moments:
    """Sufficient statistics of input-output experiments on a lag window.

    ``du`` has ``T`` input times, ``dy`` has ``K + 1`` output times; only lags ``0 <= l <= L``
    (``j = k - 1 - l``) are kept.

    Attributes
    ----------
    count : int
        Experiments added.
    su : (T, n_u)  sum of ``du_j``
    sy : (K+1, n_y)  sum of ``dy_k``
    syy : (K+1, n_y, n_y)  sum of ``dy_k dy_k'``
    guu : (T, L+1, n_u, n_u)  ``guu[j, d] = sum du_j du_{j+d}'`` (zero where ``j + d >= T``)
    xuy : (K+1, L+1, n_u, n_y)  ``xuy[k, l] = sum du_{k-1-l} dy_k'`` (zero outside ``0 <= k-1-l < T``)
    """

    T: int
    K: int
    n_u: int
    n_y: int
    L: int
    count: int = 0
    su: np.ndarray = field(default=None, repr=False)
    sy: np.ndarray = field(default=None, repr=False)
    syy: np.ndarray = field(default=None, repr=False)
    guu: np.ndarray = field(default=None, repr=False)
    xuy: np.ndarray = field(default=None, repr=False)

    def __post_init__(self) -> None:
        T, K, n_u, n_y, L = self.T, self.K, self.n_u, self.n_y, self.L
        if self.su is None:
            self.su = np.zeros((T, n_u))
            self.sy = np.zeros((K + 1, n_y))
            self.syy = np.zeros((K + 1, n_y, n_y))
            self.guu = np.zeros((T, L + 1, n_u, n_u))
            self.xuy = np.zeros((K + 1, L + 1, n_u, n_y))

    @classmethod
    def of(cls, du: np.ndarray, dy: np.ndarray, L: int) -> "Moments":
        """The statistics of experiments ``du (b, T, n_u)``, ``dy (b, K+1, n_y)``."""
        b, T, n_u = du.shape
        m = cls(T, dy.shape[1] - 1, n_u, dy.shape[2], int(L))
        m.add(du, dy)
        return m

    def add(self, du: np.ndarray, dy: np.ndarray) -> None:
        """Add experiments ``du (b, T, n_u)``, ``dy (b, K+1, n_y)`` (one BLAS product per lag)."""
        du = np.asarray(du, dtype=float)
        dy = np.asarray(dy, dtype=float)
        T, K1 = self.T, self.K + 1
        if du.ndim != 3 or dy.ndim != 3 or du.shape[1:] != (T, self.n_u) or dy.shape[1:] != (K1, self.n_y) \
                or du.shape[0] != dy.shape[0]:
            raise ValueError(f"Moments.add: expected du (b, {T}, {self.n_u}) and dy (b, {K1}, {self.n_y}), "
                             f"found {du.shape} and {dy.shape}")
        if du.shape[0] == 0:
            return
        self.count += du.shape[0]
        self.su += du.sum(axis=0)
        self.sy += dy.sum(axis=0)
        Ut = np.ascontiguousarray(du.transpose(1, 2, 0))     # (T, n_u, b)
        Ub = np.ascontiguousarray(du.transpose(1, 0, 2))     # (T, b, n_u)
        Yb = np.ascontiguousarray(dy.transpose(1, 0, 2))     # (K+1, b, n_y)
        self.syy += np.matmul(np.ascontiguousarray(dy.transpose(1, 2, 0)), Yb)
        for d in range(min(self.L + 1, T)):
            self.guu[:T - d, d] += np.matmul(Ut[:T - d], Ub[d:])
        for lag in range(self.L + 1):
            hi = min(T, K1 - 1 - lag)        # j < T and k = j + 1 + lag <= K
            if hi > 0:
                self.xuy[1 + lag:1 + lag + hi, lag] += np.matmul(Ut[:hi], Yb[1 + lag:1 + lag + hi])

    def merge(self, other: "Moments") -> None:
        """Add another set of statistics of the same shape."""
        if (other.T, other.K, other.n_u, other.n_y, other.L) != (self.T, self.K, self.n_u, self.n_y, self.L):
            raise ValueError("Moments.merge: statistics of different shapes")
        self.count += other.count
        for name in ("su", "sy", "syy", "guu", "xuy"):
            getattr(self, name).__iadd__(getattr(other, name))


def parameters_per_time(L: int, n_u: int) -> int:
    """Unknowns of one output time's regression, per output: the window's ``(L + 1) n_u`` plus
    the intercept. The experiments must outnumber them (:func:`markov_lsq` needs ``M >= this + 2``)."""
    return (int(L) + 1) * int(n_u) + 1


@dataclass
class NoisyMarkov:
    """Least-squares Markov parameters and what they cost.

    Attributes
    ----------
    markov : (K+1, T, n_y, n_u)  ``h_{k,j}`` on the window (zero elsewhere, and for ``j >= k``)
    markov_std : (K+1, T, n_y, n_u)  their standard errors (zero where not estimated)
    sigma : (K+1, n_y)  residual standard deviation per output time and output
    y_nominal : (K+1, n_y) or None  the reference the deviations are taken from
    experiments : int  M
    model_steps : int
    dof : int  the smallest residual degrees of freedom, ``M - (unknowns)``
    """

    markov: np.ndarray
    markov_std: np.ndarray
    sigma: np.ndarray
    y_nominal: np.ndarray | None
    experiments: int
    model_steps: int
    dof: int


def markov_lsq(m: Moments) -> NoisyMarkov:
    """Solve the per-output-time least-squares problems of paper eq. (gmarkov) from statistics.

    Centring on the experiments' means is the intercept ``c_k``. Raises ValueError when there
    are too few experiments for the window, NumericalError when the inputs do not excite it
    (a singular Gram matrix).
    """
    M, T, K, n_u, n_y, L = m.count, m.T, m.K, m.n_u, m.n_y, m.L
    need = parameters_per_time(min(L, max(K - 1, 0)), n_u) + 1
    if M < need:
        raise ValueError(f"markov_lsq: {M} experiments for {need - 1} unknowns per output time "
                         f"(lags 0..{L}, {n_u} inputs, and the intercept); at least {need} are needed")
    markov = np.zeros((K + 1, T, n_y, n_u))
    std = np.zeros_like(markov)
    sigma = np.zeros((K + 1, n_y))
    dof_min = M
    for k in range(1, K + 1):
        lo, hi = max(0, k - T), min(L, k - 1)
        if hi < lo:
            continue
        lags = np.arange(lo, hi + 1)
        js = k - 1 - lags                                 # impulse times, decreasing
        n = lags.size
        a, b = np.meshgrid(js, js, indexing="ij")
        first, d = np.minimum(a, b), np.abs(a - b)
        G = m.guu[first, d]                               # (n, n, n_u, n_u), block (a, b) for a <= b
        G = np.where((a > b)[:, :, None, None], np.swapaxes(G, 2, 3), G)
        G = G.transpose(0, 2, 1, 3).reshape(n * n_u, n * n_u)
        s_u = m.su[js].reshape(-1)
        G = G - np.outer(s_u, s_u) / M
        X = m.xuy[k, lags].reshape(n * n_u, n_y) - np.outer(s_u, m.sy[k]) / M
        YY = np.diag(m.syy[k]) - m.sy[k] ** 2 / M
        try:
            factor = cho_factor(G, lower=True, check_finite=True)
        except (LinAlgError, ValueError):
            raise NumericalError(
                f"least-squares Markov parameters: the experiments' inputs do not excite every lag at output "
                f"time k={k} (singular Gram matrix of {M} experiments); use more experiments or random inputs"
            ) from None
        theta = cho_solve(factor, X)                      # (n n_u, n_y)
        inv_diag = np.diag(cho_solve(factor, np.eye(n * n_u)))
        dof = M - n * n_u - 1
        dof_min = min(dof_min, dof)
        rss = np.maximum(YY - np.einsum("po,po->o", X, theta), 0.0)
        s2 = rss / dof
        sigma[k] = np.sqrt(s2)
        markov[k, js] = theta.reshape(n, n_u, n_y).transpose(0, 2, 1)
        std[k, js] = np.sqrt(np.maximum(inv_diag, 0.0)[:, None] * s2[None, :]).reshape(n, n_u, n_y).transpose(0, 2, 1)
    return NoisyMarkov(markov, std, sigma, None, int(M), 0, int(dof_min))


def experiment_steps(K: int) -> int:
    """Model steps of one random-input experiment: ``K`` (it runs the whole experiment horizon)."""
    return int(K)


@dataclass(frozen=True)
class ExperimentDesign:
    """What each random-input experiment of :func:`random_experiments` is, and how they are run.

    Attributes
    ----------
    eps : float
        The inputs' perturbation, ``+-eps`` (> 0).
    K : int
        Steps per experiment (>= the nominal's horizon ``N``).
    max_lag : int
        ``L``: the lags ``0 .. L`` kept in the statistics (>= 0).
    seed : int
        Every draw comes from ``SeedSequence(seed, ...)`` (>= 0).
    W_sqrt : (n_u, n_u) ndarray, or None
        Factor of the process noise on the inputs (``identify.experiment_noise``), or None.
    V_sqrt : (n_y, n_y) ndarray, or None
        Factor of the measurement noise on the outputs, or None.
    max_rollouts : int
        Rollouts per batch at most (>= 1; the results do not depend on it).
    """

    eps: float
    K: int
    max_lag: int
    seed: int = 0
    W_sqrt: np.ndarray | None = None
    V_sqrt: np.ndarray | None = None
    max_rollouts: int = 100_000

    def __post_init__(self) -> None:
        name = "ExperimentDesign"
        eps = float(self.eps)
        if not (np.isfinite(eps) and eps > 0):
            raise ValueError(f"{name}: eps must be a finite number > 0, found {self.eps!r}")
        K = check.positive_int(name, "K", self.K)
        max_lag = check.nonnegative_int(name, "max_lag", self.max_lag)
        seed = check.nonnegative_int(name, "seed", self.seed)
        W = check.optional_array(name, "W_sqrt", self.W_sqrt, (None, None), ("n_u", "n_u"))
        V = check.optional_array(name, "V_sqrt", self.V_sqrt, (None, None), ("n_y", "n_y"))
        for key, M in (("W_sqrt", W), ("V_sqrt", V)):
            if M is not None and M.shape[0] != M.shape[1]:
                raise ValueError(f"{name}: {key} must be square, found {M.shape}")
        rows = check.positive_int(name, "max_rollouts", self.max_rollouts)
        for key, value in dict(eps=eps, K=K, max_lag=max_lag, seed=seed, W_sqrt=W, V_sqrt=V,
                               max_rollouts=rows).items():
            object.__setattr__(self, key, value)



@dataclass(frozen=True)
class _Plan:
    """What every task of random experiments shares (sent once to each worker)."""

    x0: np.ndarray
    u_ext: np.ndarray          # (K, n_u) nominal control, held past the horizon
    y_nominal: np.ndarray      # (K+1, n_y) the reference
    eps: float
    N: int
    K: int
    L: int
    seed: int
    W_sqrt: np.ndarray | None  # (n_u, n_u): process noise on the inputs, or None
    V_sqrt: np.ndarray | None  # (n_y, n_y): measurement noise on the outputs, or None
    seeded: bool               # the model takes seeds per rollout


def _block_draws(plan: _Plan, block: int, size: int, n_u: int, n_y: int):
    """The draws of block ``block`` (``size`` experiments): signs (size, N, n_u), process noise
    (size, K, n_u) or None, measurement noise (size, K+1, n_y) or None, model seeds (size,)."""
    rng = np.random.default_rng(np.random.SeedSequence(plan.seed, spawn_key=(1, block)))
    signs = rng.integers(0, 2, size=(size, plan.N, n_u)).astype(float) * 2.0 - 1.0
    w = None if plan.W_sqrt is None else rng.standard_normal((size, plan.K, n_u)) @ plan.W_sqrt.T
    v = None if plan.V_sqrt is None else rng.standard_normal((size, plan.K + 1, n_y)) @ plan.V_sqrt.T
    seeds = rng.integers(0, 2 ** 63, size=size, dtype=np.uint64)
    return signs, w, v, seeds


def _step(model, X, U, k, seeds, seeded: bool):
    return model.step(X, U, k, seeds=seeds) if seeded else model.step(X, U, k)


def _random_task(model, plan: _Plan, task: tuple[int, int, int]) -> tuple[list[Moments], int]:
    """Experiments ``[lo, hi)`` (whole blocks but the last), run in batches of ``rows``; the
    statistics of each block (in block order) and the model steps."""
    lo, hi, rows = task
    n_u, n_y = plan.u_ext.shape[1], plan.y_nominal.shape[1]
    per = max(BLOCK, (rows // BLOCK) * BLOCK)
    out: list[Moments] = []
    steps = 0
    for c0 in range(lo, hi, per):
        c1 = min(hi, c0 + per)
        blocks = [(b0, min(c1, b0 + BLOCK)) for b0 in range(c0, c1, BLOCK)]
        draws = [_block_draws(plan, b0 // BLOCK, b1 - b0, n_u, n_y) for b0, b1 in blocks]
        du = np.concatenate([d[0] for d in draws]) * plan.eps          # (b, N, n_u)
        w = None if plan.W_sqrt is None else np.concatenate([d[1] for d in draws])
        v = None if plan.V_sqrt is None else np.concatenate([d[2] for d in draws])
        seeds = np.concatenate([d[3] for d in draws])
        b = du.shape[0]
        X = np.repeat(plan.x0[None], b, axis=0)
        dy = np.empty((b, plan.K + 1, n_y))
        Y = model.observe(X)
        dy[:, 0] = Y - plan.y_nominal[0]
        for k in range(plan.K):
            U = np.repeat(plan.u_ext[k][None], b, axis=0)
            if k < plan.N:
                U = U + du[:, k]
            if w is not None:
                U = U + w[:, k]
            X = _step(model, X, U, k, seeds, plan.seeded)
            steps += b
            dy[:, k + 1] = model.observe(X) - plan.y_nominal[k + 1]
        if v is not None:
            dy += v
        for (b0, b1) in blocks:
            out.append(Moments.of(du[b0 - c0:b1 - c0], dy[b0 - c0:b1 - c0], plan.L))
    return out, steps


def random_experiments(model, x0: np.ndarray, u: np.ndarray, design: ExperimentDesign, M: int, executor=None,
                       moments: Moments | None = None, start: int = 0) -> tuple[Moments, np.ndarray, int]:
    """Run random-input experiments ``start .. M-1`` around a nominal control.

    Experiment ``i`` applies ``u_k + eps s_k^(i) (+ w_k^(i))`` for ``k < N`` (``s`` a random
    binary sequence of +-1 per time and channel) and the nominal control (held at ``u[N-1]``)
    past the horizon, from ``x0``, for ``K`` steps, and records ``dy_k = y_k^(i) (+ v_k^(i)) -
    ybar_k`` with ``ybar`` the nominal's outputs (one rollout without perturbation; a
    stochastic model's, seeded too). ``eps``, ``K``, the lag window, the seed, the noises'
    factors ``W_sqrt``, ``V_sqrt`` and the batch size are the ``design``'s
    (:class:`ExperimentDesign`).

    Every draw (the signs, the noises, a stochastic model's seeds) comes from the generator of
    its block of :data:`BLOCK` experiments, ``SeedSequence(seed, spawn_key=(1, block))``, and
    the statistics are summed per block in block order: the results depend on ``seed`` and
    ``M`` only, not on the executor's tasks or ``max_rollouts``, and experiments ``start ..
    M-1`` added to the statistics of ``0 .. start-1`` (``moments``; ``start`` a whole number of
    blocks) give those of ``0 .. M-1``.

    A model that declares ``stochastic = True`` and whose ``step`` takes a keyword ``seeds``
    is given ``seeds`` (B,) uint64, one per rollout and the same at every step of it; it should
    draw its noise of step ``k`` for row ``b`` from ``(seeds[b], k)`` (docs/models.md).

    Parameters
    ----------
    model : the black box (``step``, ``observe``, ``n_y``)
    x0 : (n_x,) initial state
    u : (N, n_u) nominal control
    design : ExperimentDesign
    M : int
        Experiments in all (``0 .. M-1``).
    executor : Executor, optional
        Runs the experiments in tasks of whole blocks (None: in this process).
    moments : Moments, optional
        The statistics of experiments ``0 .. start-1``, added to (None: new statistics).
    start : int
        The first experiment to run, a multiple of :data:`BLOCK` (or ``M``).

    Returns
    -------
    moments : Moments
        The statistics of experiments ``0 .. M-1``.
    y_nominal : (K+1, n_y) array
    model_steps : int
        Of this call (the nominal rollout included).
    """
    eps, K, max_lag, seed = design.eps, design.K, design.max_lag, design.seed
    N, n_u = u.shape
    if K < N:
        raise ValueError(f"random_experiments: K = {K} must be >= N = {N}")
    if start % BLOCK and start != M:
        raise ValueError(f"random_experiments: start = {start} must be a multiple of {BLOCK}")
    for key, F, n in (("W_sqrt", design.W_sqrt, n_u), ("V_sqrt", design.V_sqrt, model.n_y)):
        if F is not None and F.shape != (n, n):
            raise ValueError(f"random_experiments: the design's {key} must have shape ({n}, {n}), found {F.shape}")
    seeded = bool(getattr(model, "seeded", False))
    u_ext = np.concatenate([u, np.repeat(u[-1:], K - N, axis=0)])
    # the nominal's outputs: the reference the deviations are taken from
    nominal_seed = np.random.SeedSequence(seed, spawn_key=(0,)).generate_state(1, np.uint64)
    x = np.asarray(x0, float)[None].copy()
    y_nom = np.empty((K + 1, model.n_y))
    y_nom[0] = model.observe(x)[0]
    for k in range(K):
        x = _step(model, x, u_ext[k][None], k, nominal_seed, seeded)
        y_nom[k + 1] = model.observe(x)[0]
    steps = K
    plan = _Plan(np.asarray(x0, float), u_ext, y_nom, eps, N, K, max_lag, seed, design.W_sqrt, design.V_sqrt,
                 seeded)
    if moments is None:
        moments = Moments(N, K, n_u, model.n_y, max_lag)
    rows = design.max_rollouts
    total = M - start
    if total > 0:
        if executor is None:
            ranges = [(0, total)]
        else:
            ranges = executor.split(total, steps=K, multiple=BLOCK)
        tasks = [(start + lo, start + hi, rows) for lo, hi in ranges]
        results = [_random_task(model, plan, tasks[0])] if len(tasks) == 1 else executor.map(
            _random_task, tasks, shared=plan)
        for blocks, s in results:          # in task order, block by block
            steps += s
            for part in blocks:
                moments.merge(part)
    return moments, y_nom, steps

