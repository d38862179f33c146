"""What the linear stages pass around: the nominal, the ROM, its gains and the noise, as values.

Each is a frozen dataclass whose arrays are checked once, in ``__post_init__``, against each
other (:mod:`~soc_cli.numerics.validation`'s messages: the class, the array, the expected and
found shapes); the stages build them once from the artifacts and the resolved problem, and the
numerics take them whole instead of a dozen loose arrays. Shapes follow ``docs/design.md``
("Conventions of the linear stages"): time on the first axis, ``N`` steps, ``r`` the ROM's
largest order (rows and columns beyond the order in force at ``k`` are zero).

No array is copied (a float64 array is kept as it is), so a value built from an artifact holds
the artifact's own bits.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import validation as check

__all__ = ["Nominal", "ROM", "Gains", "NoiseModel", "rom_markov", "square_root"]


def _set(obj: object, **values: object) -> None:
    for name, value in values.items():
        object.__setattr__(obj, name, value)


@dataclass(frozen=True)
class Nominal:
    """The noise-free nominal trajectory the feedback acts around.

    Attributes
    ----------
    u : ndarray, shape (N, n_u)
        Nominal control.
    y : ndarray, shape (N+1, n_y)
        Noise-free outputs ``observe(x_k)`` along it.
    x : ndarray, shape (N+1, n_x), or None
        Noise-free states; None where the consumer needs no state-sized trajectory (the design
        stage), so that none is loaded.
    """

    u: np.ndarray
    y: np.ndarray
    x: np.ndarray | None = None

    def __post_init__(self) -> None:
        u = check.array("Nominal", "u", self.u, (None, None), ("N", "n_u"))
        N = u.shape[0]
        y = check.array("Nominal", "y", self.y, (N + 1, None), ("N+1", "n_y"))
        x = check.optional_array("Nominal", "x", self.x, (N + 1, None), ("N+1", "n_x"))
        _set(self, u=u, y=y, x=x)

    @property
    def N(self) -> int:
        return self.u.shape[0]

    @property
    def n_u(self) -> int:
        return self.u.shape[1]

    @property
    def n_y(self) -> int:
        return self.y.shape[1]

    @property
    def states(self) -> np.ndarray:
        """``x (N+1, n_x)``, or ``ValueError`` when this nominal was built without it."""
        if self.x is None:
            raise ValueError("Nominal: x (N+1, n_x) is needed here, but this nominal was built without it")
        return self.x


@dataclass(frozen=True)
class ROM:
    """A linear time-varying model ``da_{k+1} = A_k da_k + B_k du_k``, ``dy_k = C_k da_k``
    (paper eq. (rom)), with its optional performance outputs ``dz_k = C_z,k da_k``.

    Attributes
    ----------
    A : ndarray, shape (N, r, r)
    B : ndarray, shape (N, r, n_u)
    C : ndarray, shape (N+1, n_y, r)
    order : ndarray of int, shape (N+1,), or None
        ``n_k``, the order in force at each time (TV-ERA's; None for a model of fixed order).
    singular_values : ndarray, shape (N+1, m), or None
        The Hankel singular values TV-ERA truncated at each time.
    C_z : ndarray, shape (N+1, n_z, r), or None
        Performance outputs ``z = U' dx`` (``identify.performance_outputs``).
    pod_basis : ndarray, shape (n_x, n_z), or None
        The orthonormal basis ``U`` behind ``C_z`` (only with ``C_z``).
    B_w : ndarray, shape (N, r, n_w), or None
        The disturbance's channels, ``da_{k+1} = A_k da_k + B_k du_k + B_w,k w_k``, for a model
        with disturbance channels (None: the process noise enters through ``B``).
    initial_factor : ndarray, shape (r, r_0), or None
        ``T``, the ROM's image of the model's initial spread ``F``: ``da_0 = T xi`` for
        ``dx_0 = F xi``, so the filter starts with ``P_0 = T T'``. None: ``da_0 = 0``.
    D_z : ndarray, shape (N, n_z, n_u), or None
        The direct term of the model's own performance outputs,
        ``dz_k = C_z,k da_k + D_z,k du_k`` (``k < N``); None for POD outputs (no direct term).
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    order: np.ndarray | None = None
    singular_values: np.ndarray | None = None
    C_z: np.ndarray | None = None
    pod_basis: np.ndarray | None = None
    B_w: np.ndarray | None = None
    initial_factor: np.ndarray | None = None
    D_z: np.ndarray | None = None

    def __post_init__(self) -> None:
        A, B, N, r, n_u = check.system("ROM", self.A, self.B)
        C = check.array("ROM", "C", self.C, (N + 1, None, r), ("N+1", "n_y", "r"))
        order = None if self.order is None else np.asarray(self.order)
        if order is not None and order.shape != (N + 1,):
            raise ValueError(f"ROM: order must have shape ({N + 1},), found {order.shape}")
        sv = check.optional_array("ROM", "singular_values", self.singular_values, (N + 1, None), ("N+1", "m"))
        C_z = check.optional_array("ROM", "C_z", self.C_z, (N + 1, None, r), ("N+1", "n_z", "r"))
        U = self.pod_basis
        if U is not None:
            if C_z is None:
                raise ValueError("ROM: pod_basis is given without C_z, the performance outputs it spans")
            U = check.array("ROM", "pod_basis", U, (None, C_z.shape[1]), ("n_x", "n_z"))
        B_w = check.optional_array("ROM", "B_w", self.B_w, (N, r, None), ("N", "r", "n_w"))
        T = check.optional_array("ROM", "initial_factor", self.initial_factor, (r, None), ("r", "r_0"))
        D_z = self.D_z
        if D_z is not None:
            if C_z is None:
                raise ValueError("ROM: D_z is given without C_z, the performance outputs it belongs to")
            if U is not None:
                raise ValueError("ROM: D_z (the model's performance outputs) and pod_basis (POD outputs) exclude "
                                 "each other")
            D_z = check.array("ROM", "D_z", D_z, (N, C_z.shape[1], n_u), ("N", "n_z", "n_u"))
        _set(self, A=A, B=B, C=C, order=order, singular_values=sv, C_z=C_z, pod_basis=U, B_w=B_w,
             initial_factor=T, D_z=D_z)

    @property
    def N(self) -> int:
        return self.A.shape[0]

    @property
    def r(self) -> int:
        return self.A.shape[1]

    @property
    def n_u(self) -> int:
        return self.B.shape[2]

    @property
    def n_y(self) -> int:
        return self.C.shape[1]

    @property
    def has_performance_outputs(self) -> bool:
        return self.C_z is not None

    @property
    def noise_input(self) -> np.ndarray:
        """The channels the process noise enters by: ``B_w`` where the ROM has them, else ``B``."""
        return self.B if self.B_w is None else self.B_w

    def initial_cov(self, fallback: float) -> np.ndarray:
        """The filter's ``P_0 (r, r)``: ``T T'`` where the ROM has the initial spread's image
        ``T``, else ``fallback I_r`` (``design.initial_cov``)."""
        if self.initial_factor is None:
            return fallback * np.eye(self.r)
        T = self.initial_factor
        return T @ T.T

    def markov(self, performance: bool = False) -> np.ndarray:
        """The model's Markov parameters ``C_k A_{k-1} ... A_{j+1} B_j`` (:func:`rom_markov`),
        ``(N+1, N, n_y, n_u)``; of ``z`` (``(N+1, N, n_z, n_u)``) with ``performance``."""
        if performance and self.C_z is None:
            raise ValueError("ROM.markov: performance=True, but this ROM has no performance outputs C_z")
        return rom_markov(self.A, self.B, self.C_z if performance else self.C)


@dataclass(frozen=True)
class Gains:
    """LQR and Kalman gains designed on a :class:`ROM` (``docs/design.md``, the recursions).

    Attributes
    ----------
    L : ndarray, shape (N, n_u, r)
        LQR gains, ``du_k = -L_k da_hat_k``.
    K : ndarray, shape (N+1, r, n_y)
        Kalman gains, ``K[0] = 0``.
    S : ndarray, shape (N+1, r, r), or None
        LQR cost-to-go (None where it is not kept).
    P : ndarray, shape (N+1, r, r), or None
        Kalman filtered covariances (None where they are not kept).
    Q : ndarray, shape (N+1, r, r), or None
        The LQR's state weights, ``Q[N] = Q_N`` (a gains.h5 made before they were stored has
        none: :func:`~soc_cli.numerics.control.weights.rom_state_weights_of` recovers them).
    R : ndarray, shape (N, n_u, n_u), or None
        Per-step control weights where the task's performance outputs add to them (None: the
        design's constant ``R``).
    M : ndarray, shape (N, r, n_u), or None
        The LQR's cross weights ``2 da' M du`` (the task on performance outputs with a direct term).
    L_u : ndarray, shape (N, n_u, n_u), or None
        With the task's rate weight: the gains on the move applied last,
        ``du_k = -L_k da_hat_k - L_u,k du_{k-1}`` (:mod:`~soc_cli.numerics.control.rate`).
    S_u : ndarray, shape (N+1, r + n_u, n_u), or None
        With the rate weight: the columns of ``du_{k-1}`` of the cost-to-go on ``[da; du_{k-1}]``
        (``S`` is its ``da`` block).
    R_d : ndarray, shape (n_u, n_u), or None
        The rate weight the gains were designed with (with ``L_u`` and ``S_u``).
    """

    L: np.ndarray
    K: np.ndarray
    S: np.ndarray | None = None
    P: np.ndarray | None = None
    Q: np.ndarray | None = None
    R: np.ndarray | None = None
    M: np.ndarray | None = None
    L_u: np.ndarray | None = None
    S_u: np.ndarray | None = None
    R_d: np.ndarray | None = None

    def __post_init__(self) -> None:
        L = check.array("Gains", "L", self.L, (None, None, None), ("N", "n_u", "r"))
        N, _, r = L.shape
        K = check.array("Gains", "K", self.K, (N + 1, r, None), ("N+1", "r", "n_y"))
        square = ((N + 1, r, r), ("N+1", "r", "r"))
        S, P, Q = (check.optional_array("Gains", name, value, *square)
                   for name, value in (("S", self.S), ("P", self.P), ("Q", self.Q)))
        R = check.optional_array("Gains", "R", self.R, (N, L.shape[1], L.shape[1]), ("N", "n_u", "n_u"))
        M = check.optional_array("Gains", "M", self.M, (N, r, L.shape[1]), ("N", "r", "n_u"))
        n_u = L.shape[1]
        L_u = check.optional_array("Gains", "L_u", self.L_u, (N, n_u, n_u), ("N", "n_u", "n_u"))
        S_u = check.optional_array("Gains", "S_u", self.S_u, (N + 1, r + n_u, n_u), ("N+1", "r+n_u", "n_u"))
        R_d = check.optional_array("Gains", "R_d", self.R_d, (n_u, n_u), ("n_u", "n_u"))
        if (L_u is None) != (R_d is None):
            raise ValueError("Gains: the gains on the move applied last (L_u) and the rate weight R_d go together")
        _set(self, L=L, K=K, S=S, P=P, Q=Q, R=R, M=M, L_u=L_u, S_u=S_u, R_d=R_d)

    @property
    def N(self) -> int:
        return self.L.shape[0]

    @property
    def r(self) -> int:
        return self.L.shape[2]

    def check_fits(self, rom: ROM, routine: str = "Gains") -> None:
        """``ValueError`` unless these gains were designed on a model of ``rom``'s sizes."""
        want = {"N": rom.N, "n_u": rom.n_u, "r": rom.r, "n_y": rom.n_y}
        have = {"N": self.N, "n_u": self.L.shape[1], "r": self.r, "n_y": self.K.shape[2]}
        wrong = [k for k in want if want[k] != have[k]]
        if wrong:
            raise ValueError(
                f"{routine}: the gains do not fit the ROM: " + ", ".join(f"{k} = {have[k]} (ROM: {want[k]})"
                                                                           for k in wrong)
            )

    def require(self, routine: str, *names: str) -> None:
        """``ValueError`` naming those of ``names`` (``"S"``, ``"P"``) these gains do not hold."""
        missing = [n for n in names if getattr(self, n) is None]
        if missing:
            raise ValueError(f"{routine}: needs the gains' {', '.join(missing)}, which were not kept")


def square_root(M: np.ndarray) -> np.ndarray:
    """A square root ``F`` with ``F F' = M`` of a symmetric PSD matrix (eigen-decomposition)."""
    vals, vecs = np.linalg.eigh(M)
    return vecs * np.sqrt(np.clip(vals, 0.0, None))


@dataclass(frozen=True)
class NoiseModel:
    """The noise of the runs and of the filters (``docs/design.md``: process noise on the inputs,
    or on a model's disturbance channels, measurement noise on the outputs, a spread of the
    initial state).

    Attributes
    ----------
    W : ndarray, shape (n_u, n_u), or (n_w, n_w) with ``disturbance``
        Process noise covariance (added to the control; with ``disturbance`` given to the
        model's ``step(x, u, k, w)`` instead).
    V : ndarray, shape (n_y, n_y)
        Measurement noise covariance.
    initial_var : ndarray, shape (n_x,)
        Variances of the initial state about ``initial_state()`` (a diagonal ``Sigma_0``).
    W_sqrt, V_sqrt : ndarray, or None
        Square roots (``W_sqrt W_sqrt' = W``); None: :func:`square_root`'s.
    initial_std : ndarray, shape (n_x,), derived
        ``sqrt(initial_var)``.
    disturbance : bool
        The process noise is the model's disturbance ``w`` (its ``n_w`` channels), not added to
        the control.
    initial_factor : ndarray, shape (n_x, r), or None
        A factor ``F`` of a non-diagonal ``Sigma_0 = F F'`` (the initial draws are ``F xi``,
        ``xi ~ N(0, I_r)``); None: the diagonal ``initial_var``.
    """

    W: np.ndarray
    V: np.ndarray
    initial_var: np.ndarray
    W_sqrt: np.ndarray | None = None
    V_sqrt: np.ndarray | None = None
    initial_std: np.ndarray = field(init=False, repr=False)
    disturbance: bool = False
    initial_factor: np.ndarray | None = None

    def __post_init__(self) -> None:
        W = check.array("NoiseModel", "W", self.W, (None, None), ("n_u", "n_u"))
        V = check.array("NoiseModel", "V", self.V, (None, None), ("n_y", "n_y"))
        for name, M in (("W", W), ("V", V)):
            if M.shape[0] != M.shape[1]:
                raise ValueError(f"NoiseModel: {name} must be square, found {M.shape}")
        var = check.array("NoiseModel", "initial_var", self.initial_var, (None,), ("n_x",))
        if np.any(var < 0):
            raise ValueError("NoiseModel: initial_var must be >= 0")
        W_sqrt = square_root(W) if self.W_sqrt is None else check.array("NoiseModel", "W_sqrt", self.W_sqrt, W.shape)
        V_sqrt = square_root(V) if self.V_sqrt is None else check.array("NoiseModel", "V_sqrt", self.V_sqrt, V.shape)
        F = check.optional_array("NoiseModel", "initial_factor", self.initial_factor, (var.shape[0], None),
                                 ("n_x", "r"))
        _set(self, W=W, V=V, initial_var=var, W_sqrt=W_sqrt, V_sqrt=V_sqrt, initial_std=np.sqrt(var),
             disturbance=bool(self.disturbance), initial_factor=F)

    @property
    def n_u(self) -> int:
        """The process noise's channels (n_u, or n_w with ``disturbance``)."""
        return self.W.shape[0]

    @property
    def n_y(self) -> int:
        return self.V.shape[0]

    @property
    def initial_cov(self) -> np.ndarray:
        """``Sigma_0 (n_x, n_x)``, formed: for the full-order oracle only."""
        F = self.initial_factor
        return np.diag(self.initial_var) if F is None else F @ F.T


def rom_markov(A: np.ndarray, B: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Markov parameters of a time-varying model, ``C_k A_{k-1} ... A_{j+1} B_j``.

    Parameters
    ----------
    A : ndarray, shape (N, r, r)
    B : ndarray, shape (N, r, n_u)
    C : ndarray, shape (N+1, n_y, r)

    Returns
    -------
    ndarray, shape (N+1, N, n_y, n_u)
        Entry ``[k, j]`` is ``C_k A_{k-1} ... A_{j+1} B_j`` for ``j < k`` (``C_k B_{k-1}`` for
        ``j = k-1``) and zero for ``j >= k``, as in paper eq. (input_output).
    """
    A, B, N, r, n_u = check.system("rom_markov", A, B)
    C = check.array("rom_markov", "C", C, (N + 1, None, r), ("N+1", "n_y", "r"))
    n_y = C.shape[1]
    out = np.zeros((N + 1, N, n_y, n_u))
    # Phi[j] = A_{k-1} ... A_{j+1} B_j for the current k: one batched product per step
    # instead of re-multiplying every chain, O(N^2 r^2 n_u) in total.
    Phi = np.zeros((N, r, n_u))
    for k in range(N):
        Phi[:k] = A[k] @ Phi[:k]
        Phi[k] = B[k]
        out[k + 1, : k + 1] = C[k + 1] @ Phi[: k + 1]
    return out
