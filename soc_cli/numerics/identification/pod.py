"""Proper orthogonal decomposition of snapshots too many to store: a two-pass randomized SVD.

The POD basis of snapshots ``d_1 .. d_M`` (each ``(n_x,)``, the rows of ``D (M, n_x)``) is the
leading right singular vectors of ``D``: the ``r`` orthonormal directions that capture the most
of ``sum_s ||d_s||^2``. The identify stage takes its snapshots from the impulse experiments
(``n_u N (L + 1)`` state deviations of ``n_x`` states each), which it can replay but not store.

The algorithm is the randomized range finder followed by a Rayleigh-Ritz step (Halko,
Martinsson & Tropp 2011, SIAM Review 53(2), Algorithms 4.1 and 5.1), one pass over the
snapshots each:

1. :class:`RangeSketch` accumulates ``Y = D' Omega`` (``n_x x l``, ``l = r + oversample``) with
   a Rademacher test matrix ``Omega (M, l)``; ``Q = orth(Y)`` spans (almost) the leading
   ``l``-dimensional row space of ``D``.
2. The caller projects every snapshot, ``p_s = Q' d_s`` (e.g. :class:`~.markov.StateProjection`
   with ``U = Q``, which keeps them as generalized Markov parameters); :func:`ritz_pod` takes
   the SVD of the small ``P (M, l)``, ``P = W S V'``, and returns ``U = Q V[:, :r]``. Within the
   range of ``Q`` this is the exact POD, and ``U' d_s = V[:, :r]' p_s`` exactly.

Work is ``2 l n_x`` flops per snapshot per pass (BLAS-3 products, no factorization per block);
no ``n_x x n_x`` or ``M x M`` matrix is formed. The test matrix's entry for snapshot
``(k, j, i)`` and column ``c`` is a hash (splitmix64) of ``(key, k, j, i, c)``: deterministic,
random-access, and the same whatever order or blocks the snapshots arrive in. The sketch is
summed in a fixed order, per impulse time ``j`` over ``k`` and then over a binary tree of the
impulse times (:class:`RangeSketch`), so the basis is bit-identical however the experiments are
chunked and spread over an executor's tasks; memory is ``O(log N)`` sketches of ``n_x l``
floats plus a partial one per impulse time whose experiments are running. The range found
captures everything but a few multiples of the energy beyond the ``l``-th singular value (Halko
et al., Thm. 10.7); :attr:`PODBasis.outside` reports the share of the energy that ``Q`` missed,
measured exactly in the second pass.
"""

from __future__ import annotations

import operator
from dataclasses import dataclass

import numpy as np

__all__ = ["OVERSAMPLE", "SKETCH_KEY", "PODBasis", "RangeSketch", "SketchParts", "pod_basis", "rademacher",
           "ritz_pod"]

_U64 = np.uint64

# The sketch's extra columns, l = r + OVERSAMPLE. Measured on the paper's slab (n_x = 100, 70845
# snapshots): 20 puts r = 5..20 modes within 5e-4 rad of the batch SVD's and their energy share
# within 1e-10 of the optimum; 10 only within 2e-2 rad (and 1e-6); 40 within 1e-6 rad.
OVERSAMPLE = 20
# The seed of the test matrix (fixed: the POD is a deterministic function of the snapshots).
SKETCH_KEY = 0


def _splitmix64(z: np.ndarray) -> np.ndarray:
    """The splitmix64 finalizer (Steele, Lea & Flood 2014), elementwise on uint64 (wrapping)."""
    z = z + _U64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> _U64(30))) * _U64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> _U64(27))) * _U64(0x94D049BB133111EB)
    return z ^ (z >> _U64(31))


def rademacher(key: int, k: int, j: np.ndarray, i: np.ndarray, width: int) -> np.ndarray:
    """Rows of the Rademacher test matrix for snapshots ``(k, j[b], i[b])``: ``(b, width)`` of +-1.

    Entry ``c`` of a row is the top bit of ``splitmix64(splitmix64(key ^ index) + c)`` with
    ``index = k 2^40 + j 2^16 + i`` (``k, j < 2^24``, ``i < 2^16``).
    """
    j = np.asarray(j, dtype=np.int64)
    i = np.asarray(i, dtype=np.int64)
    with np.errstate(over="ignore"):
        index = (_U64(k) << _U64(40)) | (j.astype(_U64) << _U64(16)) | i.astype(_U64)
        base = _splitmix64(index ^ _U64(key))
        z = _splitmix64(base[:, None] + np.arange(width, dtype=_U64)[None, :])
    return 1.0 - 2.0 * (z >> _U64(63)).astype(float)


class RangeSketch:
    """Pass 1: ``Y = sum_s d_s omega_s'`` over the snapshots, summed in a fixed order; a
    distributable ``on_states`` sink of :func:`~.markov.impulse_experiments`.

    The snapshots come in *j-blocks*: those of one impulse time ``j`` at one output time ``k``,
    the rows of one call that share ``j`` (the experiments' ``n_u n_signs`` rows). Each block's
    term ``D_j' Omega_j`` is its own BLAS product of a fixed shape, added to the block's partial
    sketch ``Y_j`` in the order of the calls (increasing ``k``). A block is *retired* when its
    snapshots are complete (:meth:`retire`): ``Y_j`` becomes leaf ``j`` of the perfect binary
    tree over the impulse times, pushed on a binary-counter stack whose top two nodes are merged
    while they are siblings, ``(l+1, m) = (l, 2m) + (l, 2m+1)``. A sketch of part of the
    impulse times (:meth:`parts`, a task's share) keeps the maximal aligned dyadic intervals of
    its range, and :meth:`merge` pushes them with the same rule. Every node is therefore the same
    expression of its leaves however the impulse times were split into calls, chunks and tasks,
    and :attr:`Y` (the remaining nodes added left to right) is bit-identical whatever the split,
    provided the blocks' snapshots are.

    Memory: ``O(log N)`` nodes of ``n_x x width``, plus one partial per open block (an impulse
    time with snapshots still to come: :attr:`block_states` state-sized columns each).

    Parameters
    ----------
    n_x : int
        Length of a snapshot.
    width : int
        Columns of the sketch, ``l = r + oversample`` (at most ``n_x`` are kept by :meth:`basis`).
    key : int
        Seed of the test matrix.
    """

    def __init__(self, n_x: int, width: int, key: int = SKETCH_KEY) -> None:
        n_x, width, key = (operator.index(v) for v in (n_x, width, key))
        if n_x < 1 or width < 1 or key < 0:
            raise ValueError(f"RangeSketch: need n_x >= 1, width >= 1, key >= 0; found {n_x}, {width}, {key}")
        self.n_x, self.width, self.key = n_x, width, key
        self.snapshots = 0
        self._stack: list[tuple[int, int, np.ndarray]] = []   # (level l, index m, sum of leaves m 2^l ..)
        # open blocks: impulse times lo <= j < hi, partial Y_j in slot j % len(ring) (made on first use)
        self._ring: np.ndarray | None = None
        self._lo = self._hi = 0

    @property
    def block_states(self) -> int:
        """State-sized columns an open block's partial holds (``width``)."""
        return self.width

    def parts(self) -> "SketchParts":
        """A picklable factory of empty sketches, one per task: ``parts(j_lo, j_hi)``."""
        return SketchParts(self.n_x, self.width, self.key)

    def __call__(self, k: int, j: np.ndarray, i: np.ndarray, D: np.ndarray) -> None:
        """Add snapshots ``D (b, n_x)`` labelled ``(k, j[b], i[b])``: whole j-blocks, by increasing
        ``j`` without gaps (``j = j0 .. j0+n-1``, each on the same number of consecutive rows).
        Equal labels share a row of the test matrix (the two signs of a central difference sketch
        their sum). A block below the open ones was retired: adding to it is an error; one above
        them closes (retires) the open ones first."""
        D = np.asarray(D, dtype=float)
        j = np.asarray(j)
        if D.ndim != 2 or D.shape[1] != self.n_x or D.shape[0] != len(j):
            raise ValueError(f"RangeSketch: D must have shape ({len(j)}, {self.n_x}), found {D.shape}")
        if D.shape[0] == 0:
            return
        j0 = int(j[0])
        n = int(j[-1]) - j0 + 1
        b = D.shape[0] // n if n > 0 else 0
        if n < 1 or b * n != D.shape[0] or not np.array_equal(j, np.repeat(np.arange(j0, j0 + n), b)):
            raise ValueError("RangeSketch: the snapshots of a call must be whole j-blocks, consecutive rows per "
                             "impulse time, impulse times j0, j0+1, ... (each with the same number of rows)")
        if j0 < self._lo:
            raise ValueError(f"RangeSketch: impulse time {j0} was retired (its partial sketch is final)")
        if j0 > self._hi:
            self.retire()
            self._lo = self._hi = j0
        self._open_to(j0 + n)
        Om = rademacher(self.key, k, j, i, self.width).reshape(n, b, self.width)
        # one product per block, (n_x, b) @ (b, width): the bits of a block do not depend on the others
        terms = np.matmul(D.reshape(n, b, self.n_x).transpose(0, 2, 1), Om)
        for ring, part in self._slots(j0, n):
            self._ring[ring] += terms[part]
        self.snapshots += D.shape[0]

    def retire(self, j: int | None = None) -> None:
        """The blocks of impulse times up to ``j`` (None: every open one) are complete: their
        partials become leaves of the tree, in increasing ``j``."""
        top = self._hi if j is None else min(self._hi, int(j) + 1)
        if top <= self._lo:
            return
        for jj in range(self._lo, top):
            _push(self._stack, (0, jj, self._ring[jj % len(self._ring)].copy()))
        self._lo = top
        if self._lo == self._hi:
            self._ring = None          # nothing open: a finished part pickles small

    def merge(self, part: "RangeSketch") -> None:
        """Add a sketch of later impulse times (a task's, in task order): its nodes are pushed
        with the same rule, after this sketch's own open blocks are retired."""
        part.retire()
        self.retire()
        floor = max(self._hi, _end(self._stack[-1]) if self._stack else 0)
        for node in part._stack:
            if node[1] << node[0] < floor:
                raise ValueError("RangeSketch.merge: the parts must come by increasing impulse times")
            _push(self._stack, node)
            floor = _end(node)
        self._lo = self._hi = floor       # impulse times below are final
        self.snapshots += part.snapshots

    @property
    def Y(self) -> np.ndarray:
        """The sketch ``(n_x, width)``: the nodes (and the open partials, as if retired now) added
        left to right."""
        stack = list(self._stack)
        for jj in range(self._lo, self._hi):
            _push(stack, (0, jj, self._ring[jj % len(self._ring)]))
        if not stack:
            return np.zeros((self.n_x, self.width))
        Y = stack[0][2].copy()
        for _, _, node in stack[1:]:
            Y += node
        return Y

    def basis(self) -> np.ndarray:
        """``Q (n_x, min(width, n_x))`` with orthonormal columns spanning the sketch's range."""
        return _orth(self.Y[:, : min(self.width, self.n_x)], "RangeSketch.basis")

    def _open_to(self, hi: int) -> None:
        """Open the blocks up to ``hi`` (zero partials), growing the ring when they do not fit."""
        if hi <= self._hi:
            return
        need = hi - self._lo
        if self._ring is None or len(self._ring) < need:
            ring = np.zeros((max(need, 2 * len(self._ring) if self._ring is not None else 8), self.n_x, self.width))
            for jj in range(self._lo, self._hi):
                ring[jj % len(ring)] = self._ring[jj % len(self._ring)]
            self._ring = ring
        for ring_slice, _ in self._slots(self._hi, hi - self._hi):
            self._ring[ring_slice] = 0.0
        self._hi = hi

    def _slots(self, j0: int, n: int) -> list[tuple[slice, slice]]:
        """The ring's slots of impulse times ``j0 .. j0+n-1``: (ring slice, slice of the n)."""
        size = len(self._ring)
        a = j0 % size
        if a + n <= size:
            return [(slice(a, a + n), slice(0, n))]
        return [(slice(a, size), slice(0, size - a)), (slice(0, n - (size - a)), slice(size - a, n))]


def _end(node: tuple[int, int, np.ndarray]) -> int:
    """The first leaf after a node's interval."""
    level, index, _ = node
    return (index + 1) << level


def _push(stack: list, node: tuple[int, int, np.ndarray]) -> None:
    """Push a node; merge the top two while they are siblings ``(l, 2m), (l, 2m+1) -> (l+1, m)``."""
    stack.append(node)
    while len(stack) >= 2:
        (l1, m1, left), (l2, m2, right) = stack[-2], stack[-1]
        if not (l1 == l2 and m1 % 2 == 0 and m2 == m1 + 1):
            break
        stack[-2:] = [(l1 + 1, m1 // 2, left + right)]


@dataclass(frozen=True)
class SketchParts:
    """Makes a task's empty :class:`RangeSketch` (small to pickle: the shared plan of the tasks)."""

    n_x: int
    width: int
    key: int

    @property
    def block_states(self) -> int:
        return self.width

    def __call__(self, j_lo: int, j_hi: int) -> RangeSketch:
        """An empty sketch for the impulse times ``j_lo <= j < j_hi`` (the range is not needed:
        the blocks say their impulse times)."""
        return RangeSketch(self.n_x, self.width, self.key)


def _orth(Y: np.ndarray, who: str) -> np.ndarray:
    if not np.all(np.isfinite(Y)):
        raise ValueError(f"{who}: the sketch is not finite (non-finite snapshots)")
    return np.linalg.qr(Y)[0]


@dataclass(frozen=True)
class PODBasis:
    """Result of :func:`ritz_pod`.

    Attributes
    ----------
    U : (n_x, r) array
        Orthonormal modes by decreasing singular value; each column's largest entry (in
        magnitude) is positive.
    s : (r,) array
        Their singular values (``s_i^2``: the snapshot energy along mode ``i``).
    V : (l, r) array
        ``U = Q V``: the modes in the coordinates of the sketch's basis ``Q``.
    total : float
        ``sum_s ||d_s||^2`` over the snapshots.
    outside : float
        Share of ``total`` outside the range of ``Q`` (what the sketch missed).
    """

    U: np.ndarray
    s: np.ndarray
    V: np.ndarray
    total: float
    outside: float

    @property
    def captured(self) -> float:
        """Share of the snapshot energy along the modes, ``sum_i s_i^2 / total``."""
        return float(np.sum(self.s**2) / self.total) if self.total > 0 else 0.0


def ritz_pod(Q: np.ndarray, P: np.ndarray, modes: int, total: float) -> PODBasis:
    """Pass 2's Rayleigh-Ritz step: the POD within the range of ``Q``.

    Parameters
    ----------
    Q : (n_x, l) array
        Orthonormal columns (:meth:`RangeSketch.basis`).
    P : (M, l) array
        The snapshots' coordinates ``Q' d_s`` (rows may come in any order; zero rows are harmless).
    modes : int
        Modes wanted. Fewer are returned when the snapshots span fewer directions: singular
        values below ``max(M, l) eps s_max`` are round-off, not modes.
    total : float
        ``sum_s ||d_s||^2`` (for :attr:`PODBasis.outside`).
    """
    Q = np.asarray(Q, dtype=float)
    P = np.asarray(P, dtype=float)
    if Q.ndim != 2 or P.ndim != 2 or P.shape[1] != Q.shape[1]:
        raise ValueError(f"ritz_pod: Q must be (n_x, l) and P (M, l); found {Q.shape} and {P.shape}")
    modes = operator.index(modes)
    if modes < 1:
        raise ValueError(f"ritz_pod: modes must be >= 1, found {modes}")
    _, s, Vt = np.linalg.svd(P, full_matrices=False)
    tol = max(P.shape) * np.finfo(float).eps * (s[0] if s.size else 0.0)
    r = min(modes, int(np.count_nonzero(s > tol)))
    V = Vt[:r].T
    U = Q @ V
    flip = np.sign(U[np.argmax(np.abs(U), axis=0), np.arange(r)])
    flip = np.where(flip == 0, 1.0, flip)
    inside = float(np.sum(s**2))
    outside = max(0.0, 1.0 - inside / total) if total > 0 else 0.0
    return PODBasis(U=U * flip, s=s[:r].copy(), V=V * flip, total=float(total), outside=outside)


def pod_basis(snapshots: np.ndarray, modes: int, oversample: int = OVERSAMPLE, key: int = SKETCH_KEY) -> PODBasis:
    """Both passes over a stored snapshot matrix ``(M, n_x)`` (small problems and tests): row
    ``s`` is labelled ``(k, j, i) = (0, s, 0)`` in the test matrix; the sketch is one product."""
    D = np.asarray(snapshots, dtype=float)
    if D.ndim != 2:
        raise ValueError(f"pod_basis: snapshots must have shape (M, n_x), found {D.shape}")
    width = modes + oversample
    rows = np.arange(D.shape[0])
    Y = D.T @ rademacher(key, 0, rows, np.zeros_like(rows), width)
    Q = _orth(Y[:, : min(width, D.shape[1])], "pod_basis")
    return ritz_pod(Q, D @ Q, modes, float(np.einsum("ij,ij->", D, D)))
