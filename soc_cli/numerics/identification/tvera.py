"""Time-varying eigensystem realization algorithm (TV-ERA).

Builds a reduced-order linear time-varying model ``(A[k], B[k], C[k])`` from the generalized
Markov parameters of impulse experiments, as in Sec. III.C of the method paper (eqs. (hankel),
(svd), (ltv_id)) and Majji, Juang & Junkins (2010), "Time-varying eigensystem realization
algorithm", J. Guid. Control Dyn. 33(1).

Conventions (docs/design.md, "Conventions of the linear stages"):

- ``markov`` has shape ``(K+1, N, n_y, n_u)``; ``markov[k, j]`` is ``h[k, j] = dy_k / du_j``
  for ``j < k`` (entries with ``j >= k`` are never read). ``N`` is the control horizon
  (impulses at ``j = 0 .. N-1``) and ``K >= N + p - 1`` the last output time of the
  experiments, so that the Hankel matrices up to ``k = N`` are complete.
- The generalized Hankel matrix ``H_k^(p,q)`` is ``(p n_y, q n_u)`` with block ``(r, c)``
  equal to ``h[k+r, k-1-c]``; blocks with ``k-1-c < 0`` are zero because no input acts
  before time 0. It factors as ``H_k = O_k R_{k-1}``.
- The order ``n_k`` varies with time (``n_0 = 0``: nothing is reachable before the first
  input). ``A[k]`` is ``n_{k+1} x n_k``, ``B[k]`` is ``n_{k+1} x n_u`` and ``C[k]`` is
  ``n_y x n_k``; all are stored zero-padded to ``r = max_k n_k``.
"""

from __future__ import annotations

import operator
from typing import Sequence

import numpy as np
from threadpoolctl import threadpool_limits

from soc_cli.errors import NumericalError

from .. import validation as check
from ..linear import ROM

__all__ = [
    "hankel",
    "markov_rel_error",
    "noise_floor",
    "roundoff_floor",
    "select_order",
    "tvera",
    "tvera_stacked",
]


def _check_markov(routine: str, markov: object, N: int, p: int, rows_needed: int) -> np.ndarray:
    """Return ``markov`` as a float array after checking its shape against ``N`` and ``p``.

    ``rows_needed`` is the number of output times (``K+1``) the caller reads.
    """
    h = np.asarray(markov, dtype=float)
    if h.ndim != 4:
        raise ValueError(
            f"{routine}: markov must have shape (K+1, N, n_y, n_u), found {h.shape} "
            f"({h.ndim} dimensions instead of 4)"
        )
    if h.shape[1] < N:
        raise ValueError(
            f"{routine}: markov must have at least N = {N} impulse columns (axis 1), "
            f"found shape {h.shape}"
        )
    if h.shape[0] < rows_needed:
        raise ValueError(
            f"{routine}: markov must have K+1 >= {rows_needed} output times (axis 0) for "
            f"N = {N}, p = {p} (outputs up to k = N + p - 1 = {rows_needed - 1}), "
            f"found shape {h.shape}"
        )
    if h.shape[2] < 1 or h.shape[3] < 1:
        raise ValueError(f"{routine}: markov must have n_y, n_u >= 1, found shape {h.shape}")
    return h


def _hankels(h: np.ndarray, ks: np.ndarray, p: int, q: int, shift: int) -> np.ndarray:
    """Stack of generalized Hankel matrices, shape ``(len(ks), p n_y, q n_u)``.

    Block ``(r, c)`` of entry ``i`` is ``h[ks[i] + shift + r, ks[i] - 1 - c]``, zero when the
    column index is negative. The caller guarantees that every index is in range.
    """
    n_y, n_u = h.shape[2:]
    rows = ks[:, None] + shift + np.arange(p)[None, :]
    cols = ks[:, None] - 1 - np.arange(q)[None, :]
    blocks = h[rows[:, :, None], np.maximum(cols, 0)[:, None, :]]
    blocks = blocks * (cols >= 0)[:, None, :, None, None]
    return blocks.transpose(0, 1, 3, 2, 4).reshape(len(ks), p * n_y, q * n_u)


def hankel(markov: np.ndarray, k: int, p: int, q: int, shift: int = 0) -> np.ndarray:
    """Generalized Hankel matrix ``H_k^(p,q)`` of paper eq. (hankel).

    Parameters
    ----------
    markov : ndarray, shape (K+1, N, n_y, n_u)
        Generalized Markov parameters, ``markov[k, j] = h[k, j]``.
    k : int
        Time index, ``0 <= k <= N``.
    p, q : int
        Block rows and block columns.
    shift : int, optional
        Row shift: ``shift = 1`` gives the shifted Hankel matrix ``O_{k+1} A_k R_{k-1}``
        used to compute ``A_k``.

    Returns
    -------
    ndarray, shape (p n_y, q n_u)
        Block ``(r, c)`` is ``h[k + shift + r, k - 1 - c]`` (zero where ``k - 1 - c < 0``).
    """
    p = check.positive_int("hankel", "p", p)
    q = check.positive_int("hankel", "q", q)
    k = operator.index(k)
    shift = operator.index(shift)
    h = np.asarray(markov, dtype=float)
    if h.ndim != 4:
        raise ValueError(f"hankel: markov must have shape (K+1, N, n_y, n_u), found {h.shape}")
    if not 0 <= k <= h.shape[1]:
        raise ValueError(f"hankel: k must be in [0, N = {h.shape[1]}], found {k}")
    if k + shift < 0 or k + shift + p - 1 > h.shape[0] - 1:
        raise ValueError(
            f"hankel: rows k + shift .. k + shift + p - 1 = {k + shift} .. {k + shift + p - 1} "
            f"must lie in [0, K = {h.shape[0] - 1}] (markov shape {h.shape})"
        )
    return _hankels(h, np.array([k]), p, q, shift)[0]


def roundoff_floor(
    y_scale: float,
    impulse: float,
    p: int,
    q: int,
    n_y: int,
    n_u: int,
    safety: float | None = None,
    eps: float | None = None,
) -> float:
    """Singular-value floor below which a Hankel direction is round-off, not response.

    A Markov parameter is estimated as ``(y_impulse - y_nominal) / impulse``: the difference
    of two simulated outputs of magnitude about ``y_scale``, each rounded to relative machine
    precision, divided by the impulse. Each entry therefore carries an absolute error of
    about ``eps * y_scale / impulse`` (cancellation). A ``(p n_y) x (q n_u)`` matrix whose
    entries are bounded by ``e`` has spectral norm at most ``sqrt(p n_y q n_u) * e`` (the
    Frobenius bound), so no singular value of pure round-off exceeds that. The safety factor
    covers the round-off accumulated by the simulator itself over hundreds of time steps and
    solves (the outputs are not correctly rounded, only accurate to some multiple of eps);
    100 leaves about two decades of margin, while a genuine response direction of a
    well-scaled experiment lies many decades above it.

    A model whose outputs are coarser than float64 (``eps``: float32's 1.2e-7) is dominated by
    the rounding of what it returns, which the bound above already covers (for noise of random
    signs the Frobenius bound lies about ``sqrt(min(p n_y, q n_u))`` above the spectral norm);
    its default safety is 1. Measured on heat1d returning float32 (the paper's config): safety
    100 puts the floor above every singular value (order 0), safety 1 gives order 9 and the
    float64 ROM's closed-loop cost (158.19 against 158.21).

    Parameters
    ----------
    y_scale : float
        Typical magnitude of the outputs, e.g. ``max |y|`` over the nominal trajectory.
    impulse : float
        Size of the input impulse of the experiments (> 0).
    p, q : int
        Hankel block rows and columns.
    n_y, n_u : int
        Numbers of outputs and inputs.
    safety : float, optional
        Multiplier for accumulated simulation round-off; default 100 for a float64 model, 1
        for a coarser one.
    eps : float, optional
        The model's machine epsilon (the precision of the outputs it returns, e.g. 1.2e-7 for
        a float32 model); default float64's.

    Returns
    -------
    float
        ``safety * eps * y_scale / impulse * sqrt(p n_y q n_u)``.
    """
    for name, value in (("p", p), ("q", q), ("n_y", n_y), ("n_u", n_u)):
        check.positive_int("roundoff_floor", name, value)
    if not (np.isfinite(y_scale) and y_scale >= 0):
        raise ValueError(f"roundoff_floor: y_scale must be finite and >= 0, found {y_scale!r}")
    if not (np.isfinite(impulse) and impulse > 0):
        raise ValueError(f"roundoff_floor: impulse must be finite and > 0, found {impulse!r}")
    if eps is None:
        eps = np.finfo(float).eps
    elif not (np.isfinite(eps) and 0 < eps < 1):
        raise ValueError(f"roundoff_floor: eps must be in (0, 1), found {eps!r}")
    if safety is None:
        safety = 100.0 if eps <= np.finfo(float).eps else 1.0
    if not (np.isfinite(safety) and safety > 0):
        raise ValueError(f"roundoff_floor: safety must be finite and > 0, found {safety!r}")
    return float(safety * eps * y_scale / impulse * np.sqrt(p * n_y * q * n_u))


def noise_floor(markov_std: np.ndarray, N: int, p: int, q: int, safety: float = 1.0) -> np.ndarray:
    """Singular-value floor of each Hankel matrix from the Markov parameters' standard errors.

    A Hankel matrix estimated from noisy experiments is ``H_k + E_k``, with the errors of its
    entries of standard deviations ``S_k`` (the Hankel matrix of ``markov_std``, the same blocks
    as ``H_k``). Whatever their correlations, ``E ||E_k||_2 <= E ||E_k||_F <= ||S_k||_F``
    (Jensen), so no singular value that noise alone makes is expected above the Frobenius norm
    of ``S_k``; for independent errors of equal size the spectral norm is about ``(sqrt(m) +
    sqrt(n)) sigma`` against ``sqrt(m n) sigma`` for ``m x n`` blocks, a margin of ``sqrt(min(m,
    n)) / 2`` (about 4 for the paper's 75 x 75) that serves as the safety factor: ``safety`` 1
    is the default. A direction of the response above the floor is resolved by the experiments.

    Parameters
    ----------
    markov_std : ndarray, shape (K+1, N', n_y, n_u)
        Standard errors of ``markov``, ``K >= N + p - 1``.
    N, p, q : int
        Horizon and Hankel blocks.
    safety : float
        Multiplier (> 0).

    Returns
    -------
    ndarray, shape (N+1,)
        ``safety * ||S_k||_F`` for ``k = 0 .. N``.
    """
    N = check.positive_int("noise_floor", "N", N)
    p = check.positive_int("noise_floor", "p", p)
    q = check.positive_int("noise_floor", "q", q)
    h = _check_markov("noise_floor", markov_std, N, p, rows_needed=N + p)
    if not (np.isfinite(safety) and safety > 0):
        raise ValueError(f"noise_floor: safety must be finite and > 0, found {safety!r}")
    S = _hankels(h, np.arange(N + 1), p, q, shift=0)
    return safety * np.sqrt(np.einsum("kij,kij->k", S, S))


def select_order(s: np.ndarray, rank_tol: float, floor: float, cap: int | None = None) -> int:
    """Number of leading Hankel singular values to keep (docs/design.md, "Order selection").

    Keeps ``s_i > rank_tol * s_max`` and ``s_i > floor``, at most ``cap`` of them. The result
    never exceeds ``len(s) = min(p n_y, q n_u)``; an all-zero ``s`` gives 0.

    Parameters
    ----------
    s : ndarray, shape (m,)
        Singular values in non-increasing order.
    rank_tol : float
        Relative threshold, ``0 <= rank_tol < 1``.
    floor : float
        Absolute threshold (the round-off floor), ``>= 0``.
    cap : int or None, optional
        Largest order allowed; ``None`` for no cap.

    Returns
    -------
    int
        The order ``n``.
    """
    s = np.asarray(s, dtype=float)
    if s.ndim != 1:
        raise ValueError(f"select_order: s must have shape (m,), found {s.shape}")
    if not np.all(np.isfinite(s)) or np.any(s < 0) or np.any(np.diff(s) > 0):
        raise ValueError("select_order: s must be finite, non-negative and non-increasing")
    if not (np.isfinite(rank_tol) and 0 <= rank_tol < 1):
        raise ValueError(f"select_order: rank_tol must be in [0, 1), found {rank_tol!r}")
    if not (np.isfinite(floor) and floor >= 0):
        raise ValueError(f"select_order: floor must be finite and >= 0, found {floor!r}")
    if s.size == 0:
        return 0
    n = int(np.count_nonzero((s > rank_tol * s[0]) & (s > floor)))
    if cap is not None:
        cap = operator.index(cap)
        if cap < 0:
            raise ValueError(f"select_order: cap must be >= 0 or None, found {cap}")
        n = min(n, cap)
    return n


def tvera(
    markov: np.ndarray,
    N: int,
    p: int,
    q: int,
    rank_tol: float = 1e-8,
    floor: float | np.ndarray = 0.0,
    order: int | None = None,
    initial: np.ndarray | None = None,
) -> ROM:
    """Identify a time-varying ROM from generalized Markov parameters (TV-ERA).

    For ``k = 0 .. N`` the Hankel matrix ``H_k = U_k S_k V_k'`` (paper eqs. (hankel), (svd))
    is truncated to ``n_k`` singular values (:func:`select_order`), giving
    ``O_k = U_n S_n^{1/2}`` and ``R_{k-1} = S_n^{1/2} V_n'``. Then ``C_k`` is the first
    ``n_y`` rows of ``O_k`` and ``B_k`` the first ``n_u`` columns of ``R_k`` (eq. (ltv_id)).
    ``A_k`` comes from the shifted Hankel matrix ``H_k^shift = O_{k+1} A_k R_{k-1}``
    (blocks ``h[k+1+r, k-1-c]``) as ``A_k = S_{k+1}^{-1/2} U_{k+1}' H_k^shift V_k
    S_k^{-1/2}``. This replaces the paper's ``(O_{k+1}^down)^+ O_k^up``, which needs ``p-1``
    block rows to observe the state; the shifted form uses all ``p``. Because every ``A_k``
    maps the SVD coordinates of time ``k`` to those of time ``k+1``, the products
    ``C_k A_{k-1} ... A_{j+1} B_j`` reproduce ``h[k, j]`` (Majji et al. 2010).

    Parameters
    ----------
    markov : ndarray, shape (K+1, N', n_y, n_u)
        ``markov[k, j] = h[k, j]`` for ``j < k``, with ``K >= N + p - 1`` and ``N' >= N``
        (impulse columns beyond ``N`` are ignored).
    N : int
        Control horizon.
    p, q : int
        Hankel block rows and block columns.
    rank_tol : float, optional
        Relative singular-value threshold at each ``k``.
    floor : float or ndarray of shape (N+1,), optional
        Absolute singular-value threshold, e.g. :func:`roundoff_floor`; or one per ``k``
        (:func:`noise_floor`).
    order : int or None, optional
        Cap on the order at every ``k``; ``None`` for automatic selection. Must not exceed
        ``min(p n_y, q n_u)`` (``q n_u + r_0`` with ``initial``).
    initial : ndarray, shape (K'+1, n_y, r_0), or None
        ``g[k] = dy_k / dxi``, the outputs' response to the ``r_0`` directions of an initial
        deviation ``dx_0 = F xi`` (``K' >= N + p - 1``; ``g[0]`` is the response at ``k = 0``,
        before any step). Each ``H_k`` gets ``r_0`` more columns, ``[g[k]; ...; g[k+p-1]]``,
        and ``H_k^shift`` the same one step later: columns that are always "past" (their
        state at ``k`` is ``Phi(k, 0) T``), so A and C are shared with the inputs' and the
        returned ROM's ``initial_factor`` is ``T`` (r, r_0), the initial deviation's
        coordinates at ``k = 0`` (``H_0`` holds only these columns: ``T = S_0^{1/2} V_0'``).
        Without them the ROM has order 0 at ``k = 0`` and no coordinates for ``dx_0``.

    Returns
    -------
    ROM
        ``A`` (N, r, r), ``B`` (N, r, n_u), ``C`` (N+1, n_y, r), ``order`` (N+1,),
        ``singular_values`` (N+1, min(p n_y, q n_u)), with ``r = max_k n_k``.

    Raises
    ------
    ValueError
        Wrong shapes or arguments (including ``K < N + p - 1``).
    NumericalError
        A non-finite Markov parameter, a failed SVD, or no response at all (order 0 at
        every ``k``).
    """
    N = check.positive_int("tvera", "N", N)
    p = check.positive_int("tvera", "p", p)
    q = check.positive_int("tvera", "q", q)
    h = _check_markov("tvera", markov, N, p, rows_needed=N + p)
    n_y, n_u = h.shape[2:]
    r_0 = 0
    if initial is not None:
        initial = np.asarray(initial, dtype=float)
        if initial.ndim != 3 or initial.shape[0] < N + p or initial.shape[1] != n_y or initial.shape[2] < 1:
            raise ValueError(f"tvera: initial must have shape (>= N + p = {N + p}, n_y = {n_y}, r_0 >= 1), "
                             f"found {initial.shape}")
        if not np.all(np.isfinite(initial[: N + p])):
            raise NumericalError("TV-ERA (tvera): the initial-spread response is not finite; "
                                 "the experiment from x0 + impulse F diverged")
        r_0 = initial.shape[2]
    m = min(p * n_y, q * n_u + r_0)
    if order is not None:
        order = operator.index(order)
        if order < 1:
            raise ValueError(f"tvera: order must be >= 1 or None, found {order}")
        if order > m:
            raise ValueError(
                f"tvera: order = {order} exceeds min(p n_y, q n_u) = min({p * n_y}, {q * n_u + r_0}) "
                f"= {m}, the largest rank a Hankel matrix can have; increase p or q"
            )
    if not (np.isfinite(rank_tol) and 0 <= rank_tol < 1):
        raise ValueError(f"tvera: rank_tol must be in [0, 1), found {rank_tol!r}")
    floors = np.broadcast_to(np.asarray(floor, dtype=float), (N + 1,)) if np.ndim(floor) else None
    if floors is None and not (np.isfinite(floor) and floor >= 0):
        raise ValueError(f"tvera: floor must be finite and >= 0, found {floor!r}")
    if floors is not None and (np.shape(floor) != (N + 1,) or not np.all(np.isfinite(floors) & (floors >= 0))):
        raise ValueError(f"tvera: floor per k must be (N+1,) = ({N + 1},) finite values >= 0, found shape {np.shape(floor)}")

    # Only j < k is meaningful, and only outputs up to N + p - 1 and impulses up to N - 1 are
    # read; whatever the caller stored elsewhere does not matter.
    used = h[: N + p, :N]
    k_idx, j_idx = np.nonzero(~np.all(np.isfinite(used), axis=(2, 3)))
    bad = j_idx < k_idx
    if np.any(bad):
        k_bad, j_bad = int(k_idx[bad][0]), int(j_idx[bad][0])
        raise NumericalError(
            f"TV-ERA (tvera): Markov parameter h[k={k_bad}, j={j_bad}] is not finite; "
            "the impulse experiment diverged (reduce the impulse or check the model)"
        )

    ks = np.arange(N + 1)
    H = _hankels(h, ks, p, q, shift=0)
    H_shift = _hankels(h, ks[:N], p, q, shift=1)
    c = None
    if r_0:   # the initial spread's columns after the inputs' (always past: read at every k)
        rows = ks[:, None] + np.arange(p)[None, :]
        G = initial[rows].reshape(N + 1, p * n_y, r_0)
        c = _initial_weights(H, G)
        if c is not None:   # the realization of c_k Phi(k, 0) T: H_shift[k] takes c_k too, T is / c_0
            G_shift = G[1:] * c[:N, None, None]
            G = G * c[:, None, None]
        else:
            G_shift = G[1:]
        H = np.concatenate([H, G], axis=2)
        H_shift = np.concatenate([H_shift, G_shift], axis=2)
    U, s, Vt = _svd(H)

    n = np.array([select_order(s[k], rank_tol, floor if floors is None else float(floors[k]), order)
                  for k in ks], dtype=int)
    r = int(n.max())
    if r == 0:
        raise NumericalError(
            "TV-ERA (tvera): every Hankel matrix is below the thresholds (order 0 at all k); "
            "the experiments show no input-output response above round-off (increase the "
            "impulse, lower rank_tol, or check that the sensors see the actuators)"
        )

    # O_k = U_n S_n^{1/2}, R_{k-1} = S_n^{1/2} V_n'; only kept singular values (> 0) are
    # inverted, so the zero Hankel matrix at k = 0 needs no special case.
    root = [np.sqrt(s[k, : n[k]]) for k in ks]
    A = np.zeros((N, r, r))
    B = np.zeros((N, r, n_u))
    C = np.zeros((N + 1, n_y, r))
    for k in ks:
        C[k, :, : n[k]] = U[k, :n_y, : n[k]] * root[k]
    for k in ks[:N]:
        n0, n1 = n[k], n[k + 1]
        B[k, :n1] = root[k + 1][:, None] * Vt[k + 1, :n1, :n_u]
        core = U[k + 1, :, :n1].T @ H_shift[k] @ Vt[k, :n0].T
        A[k, :n1, :n0] = core / root[k + 1][:, None] / root[k][None, :]
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
        raise NumericalError(
            "TV-ERA (tvera): non-finite ROM matrices; singular values too close to zero were "
            "kept (raise rank_tol or use the round-off floor)"
        )
    T = None
    if r_0:
        T = np.zeros((r, r_0))
        T[: n[0]] = root[0][:, None] * Vt[0, : n[0], q * n_u:]
        if c is not None:
            T /= c[0]
    return ROM(A=A, B=B, C=C, order=n, singular_values=s, initial_factor=T)


# The initial spread's columns may outweigh the inputs' in a Hankel matrix by at most this factor
# (Frobenius norms at the same k): the response to x_0 of an unstable system grows like
# |lambda|^k (ac4: 1.07^1000 ~ 1e29) and would otherwise bury the inputs' columns in its round-off.
INITIAL_DOMINANCE = 1.0e3


def _initial_weights(H: np.ndarray, G: np.ndarray) -> np.ndarray | None:
    """``c_k = min(1, INITIAL_DOMINANCE ||H_k|| / ||G_k||)`` (N+1,) for the initial spread's
    columns ``G_k`` beside the inputs' ``H_k`` (1 where either is zero), or None when every
    ``c_k`` is 1 (the columns as given, bit for bit). Weighting the columns of time k by c_k
    realizes ``c_k Phi(k, 0) T``: consistent when ``H_shift[k]`` takes ``c_k`` too and ``T`` is
    divided by ``c_0``."""
    h = np.linalg.norm(H, axis=(1, 2))
    g = np.linalg.norm(G, axis=(1, 2))
    with np.errstate(divide="ignore", invalid="ignore"):
        c = np.where((h > 0) & (g > 0), np.minimum(1.0, INITIAL_DOMINANCE * h / g), 1.0)
    return None if np.all(c == 1.0) else c


def tvera_stacked(
    blocks: Sequence[np.ndarray],
    N: int,
    p: int,
    q: int,
    rank_tol: float = 1e-8,
    floors: Sequence[float] | None = None,
    order: int | None = None,
    initial: Sequence[np.ndarray] | None = None,
) -> tuple[ROM, np.ndarray]:
    """TV-ERA on several output blocks at once, ``[h_1; h_2; ...]``, each of equal weight.

    One ROM ``(A, B)`` serves all blocks, with one ``C`` row block per output block (the
    identify stage's sensors ``y`` and performance outputs ``z``). Each block is divided by its
    Frobenius norm over the entries TV-ERA reads (``k <= N + p - 1``, ``j < min(k, N)``), so that
    every block carries the same total energy in the Hankel matrices and neither the sensors
    nor the field dominates their SVD whatever the units or the number of rows; :func:`tvera`
    runs on the scaled stack and the rows of ``C`` are scaled back. Since the realization of
    ``D h`` is ``(A, B, D C)``, the unscaled ``C`` reproduces each block's own Markov parameters.

    Parameters
    ----------
    blocks : sequence of ndarray, shapes (K+1, N', n_b, n_u)
        Markov parameters of each output block (same ``K``, ``N'``, ``n_u``).
    N, p, q, rank_tol, order
        As :func:`tvera`.
    floors : sequence of float, optional
        Each block's own round-off floor (:func:`roundoff_floor` with its ``n_b``); the scaled
        stack's floor is ``sqrt(sum_b (floor_b / scale_b)^2)``, the Frobenius bound of the
        scaled entries' round-off. None: no floor.
    initial : sequence of ndarray, shapes (K'+1, n_b, r_0), optional
        Each block's response to the initial spread (:func:`tvera`'s ``initial``), divided by
        its block's scale; the ROM's ``initial_factor`` is then ``T``.

    Returns
    -------
    realization : ROM
        ``C`` (N+1, sum_b n_b, r) of the unscaled stacked outputs (block ``b`` is rows
        ``sum_{c<b} n_c`` onward); ``singular_values`` are the scaled stack's.
    scales : ndarray, shape (n_blocks,)
        The Frobenius norms the blocks were divided by (1 for an all-zero block).
    """
    N = check.positive_int("tvera_stacked", "N", N)
    p = check.positive_int("tvera_stacked", "p", p)
    if not blocks:
        raise ValueError("tvera_stacked: blocks must hold at least one block")
    hs = [_check_markov("tvera_stacked", b, N, p, rows_needed=N + p) for b in blocks]
    if len({h.shape[:2] + h.shape[3:] for h in hs}) != 1:
        raise ValueError(
            "tvera_stacked: blocks must agree on K+1, N' and n_u (axes 0, 1, 3), found shapes "
            + ", ".join(str(h.shape) for h in hs)
        )
    if floors is not None and len(floors) != len(hs):
        raise ValueError(f"tvera_stacked: floors must have one entry per block ({len(hs)}), found {len(floors)}")
    below = np.tril(np.ones((N + p, N), dtype=bool), k=-1)
    scales = np.array([np.linalg.norm(h[: N + p, :N][below]) for h in hs])
    scales = np.where(np.isfinite(scales) & (scales > 0), scales, 1.0)
    floor = 0.0 if floors is None else float(np.sqrt(sum((f / s) ** 2 for f, s in zip(floors, scales))))
    stacked = np.concatenate([h[: N + p, :N] / s for h, s in zip(hs, scales)], axis=2)
    g = None
    if initial is not None:   # each block's initial-spread response (tvera's initial), scaled as its block
        if len(initial) != len(hs):
            raise ValueError(f"tvera_stacked: initial must have one entry per block ({len(hs)}), found {len(initial)}")
        g = np.concatenate([np.asarray(gb, dtype=float)[: N + p] / s for gb, s in zip(initial, scales)], axis=1)
    rz = tvera(stacked, N, p, q, rank_tol=rank_tol, floor=floor, order=order, initial=g)
    row_scale = np.concatenate([np.full(h.shape[2], s) for h, s in zip(hs, scales)])
    C = rz.C * row_scale[None, :, None]
    return ROM(A=rz.A, B=rz.B, C=C, order=rz.order, singular_values=rz.singular_values,
               initial_factor=rz.initial_factor), scales


def _svd(H: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Batched thin SVD; on failure, locate the offending ``k`` for the message.

    One BLAS thread: the matrices are small, and a threaded BLAS on a busy machine spins
    (measured 8.5 s against 0.33 s for 251 SVDs of 75 x 75 with the other core taken).
    """
    try:
        with threadpool_limits(1, user_api="blas"):
            return np.linalg.svd(H, full_matrices=False)
    except np.linalg.LinAlgError:
        for k, H_k in enumerate(H):
            try:
                np.linalg.svd(H_k, full_matrices=False)
            except np.linalg.LinAlgError:
                raise NumericalError(
                    f"TV-ERA (tvera): SVD of the Hankel matrix H_k did not converge at k={k}; "
                    "the Markov parameters are badly scaled (check the impulse size)"
                ) from None
        raise


def markov_rel_error(markov_rom: np.ndarray, markov_exp: np.ndarray, N: int, max_lag: int | None = None) -> float:
    """Relative Frobenius error of ROM Markov parameters against the experiments.

    ``||ROM - exp||_F / ||exp||_F`` over ``k = 0 .. N`` and ``j < min(k, N)`` (the measured
    entries: only lags ``k - j - 1 <= max_lag`` when given).

    Parameters
    ----------
    markov_rom : ndarray, shape (N+1, N, n_y, n_u)
        From :func:`~soc_cli.numerics.linear.rom_markov`.
    markov_exp : ndarray, shape (K+1, N', n_y, n_u)
        Experiments, ``K >= N``, ``N' >= N``; only ``[:N+1, :N]`` is used.
    N : int
        Control horizon.
    max_lag : int or None
        The largest lag the experiments measured (None: every lag).

    Returns
    -------
    float
        The relative error; 0 if both are zero, ``inf`` if only the experiments are zero.
    """
    N = check.positive_int("markov_rel_error", "N", N)
    rom = np.asarray(markov_rom, dtype=float)
    if rom.ndim != 4 or rom.shape[:2] != (N + 1, N):
        raise ValueError(
            f"markov_rel_error: markov_rom must have shape ({N + 1}, {N}, n_y, n_u), "
            f"found {rom.shape}"
        )
    exp = np.asarray(markov_exp, dtype=float)
    if exp.ndim != 4 or exp.shape[0] < N + 1 or exp.shape[1] < N or exp.shape[2:] != rom.shape[2:]:
        raise ValueError(
            f"markov_rel_error: markov_exp must have shape (K+1 >= {N + 1}, >= {N}, "
            f"{rom.shape[2]}, {rom.shape[3]}), found {exp.shape}"
        )
    exp = exp[: N + 1, :N]
    below = np.tril(np.ones((N + 1, N), dtype=bool), k=-1)
    if max_lag is not None:
        below &= np.triu(np.ones((N + 1, N), dtype=bool), k=-1 - int(max_lag))
    num = np.linalg.norm((rom - exp)[below])
    den = np.linalg.norm(exp[below])
    if num == 0:
        return 0.0
    return float(num / den) if den > 0 else float("inf")
