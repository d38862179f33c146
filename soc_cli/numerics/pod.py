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

Memory is ``n_x l`` floats for ``Y`` (then ``Q``) and work ``2 l n_x`` flops per snapshot per
pass (BLAS-3 products, no factorization per block); no ``n_x x n_x`` or ``M x M`` matrix is
formed. The test matrix's entry for snapshot ``(k, j, i)`` and column ``c`` is a hash
(splitmix64) of ``(key, k, j, i, c)``: deterministic, random-access, and the same whatever
order or blocks the snapshots arrive in, so the basis does not depend on how the experiments
are chunked (beyond round-off). The range found captures everything but a few multiples of
the energy beyond the ``l``-th singular value (Halko et al., Thm. 10.7); :attr:`PODBasis.outside`
reports the share of the energy that ``Q`` missed, measured exactly in the second pass.
"""

from __future__ import annotations

import operator
from dataclasses import dataclass

import numpy as np

__all__ = ["OVERSAMPLE", "SKETCH_KEY", "PODBasis", "RangeSketch", "pod_basis", "rademacher", "ritz_pod"]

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
    """Pass 1: ``Y = sum_s d_s omega_s'`` over the snapshots, an ``on_states`` sink.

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
        self.Y = np.zeros((n_x, width))
        self.snapshots = 0

    def __call__(self, k: int, j: np.ndarray, i: np.ndarray, D: np.ndarray) -> None:
        """Add snapshots ``D (b, n_x)`` with labels ``(k, j[b], i[b])`` (equal labels share a row
        of the test matrix: the two signs of a central difference sketch their sum)."""
        D = np.asarray(D, dtype=float)
        if D.ndim != 2 or D.shape[1] != self.n_x or D.shape[0] != len(j):
            raise ValueError(f"RangeSketch: D must have shape ({len(j)}, {self.n_x}), found {D.shape}")
        self.Y += D.T @ rademacher(self.key, k, j, i, self.width)
        self.snapshots += D.shape[0]

    def basis(self) -> np.ndarray:
        """``Q (n_x, min(width, n_x))`` with orthonormal columns spanning the sketch's range."""
        Y = self.Y[:, : min(self.width, self.n_x)]
        if not np.all(np.isfinite(Y)):
            raise ValueError("RangeSketch.basis: the sketch is not finite (non-finite snapshots)")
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
    ``s`` is labelled ``(k, j, i) = (0, s, 0)`` in the test matrix."""
    D = np.asarray(snapshots, dtype=float)
    if D.ndim != 2:
        raise ValueError(f"pod_basis: snapshots must have shape (M, n_x), found {D.shape}")
    sketch = RangeSketch(D.shape[1], modes + oversample, key)
    rows = np.arange(D.shape[0])
    sketch(0, rows, np.zeros_like(rows), D)
    Q = sketch.basis()
    return ritz_pod(Q, D @ Q, modes, float(np.einsum("ij,ij->", D, D)))
