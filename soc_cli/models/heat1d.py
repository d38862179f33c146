"""The paper's nonlinear heat slab (Sec. IV), batched over rollouts.

``dT/dt = K(x, T) d2T/dx2 - eta T + sum_i b_i(x) u_i`` on ``[0, L]``; ``dT/dx = 0`` at ``x = 0``
(ghost node), ``T(L) = T_right`` (Dirichlet node, not a state). Unknowns at ``x_i = i L / n``,
``i = 0..n-1``. Backward Euler in time with ``K`` lagged at the old temperature: every rollout
has its own tridiagonal matrix. Two kernels solve them (:mod:`.tridiag` says which is in force):
a compiled sweep that builds and eliminates each rollout's system in one pass (numba), and the
numpy reference, one LAPACK ``gtsv`` call on the block-diagonal stack. The compiled sweep is
``gtsv``'s elimination without its pivoting, so the two agree bitwise where ``gtsv`` does not
swap rows and to rounding (~1e-14 relative) where it does; in both, each rollout's bits do not
depend on the batch. Unconditionally stable for any ``K >= 0`` and ``dt``.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy.linalg import lapack

from ..errors import ModelError
from ..numerics.batching import in_row_blocks
from ._physics import set_heat_physics
from .checked import check_step_args
from ..numerics import buffers, threads
from . import tridiag

__all__ = ["Heat1D"]


class Heat1D(buffers.RecycledArrays):
    """1-D nonlinear heat slab with Gaussian heaters and point sensors.

    Parameters
    ----------
    n : int
        Number of unknowns (grid points ``x_i = i L/n``; ``x = L`` is the Dirichlet node).
    length : float
        Slab length ``L`` [m].
    dt : float
        Time step [s].
    T_initial, T_right : float
        Initial temperature and the fixed temperature at ``x = L`` [F].
    K0, K_x, K_T, T_ref, T_scale, K_floor : float
        Diffusivity ``K = K0 (1 + K_x x/L) max(K_floor, 1 + K_T (T - T_ref)/T_scale)`` [m^2/s].
    eta : float
        Convective loss coefficient [1/s].
    heater_nodes : sequence of int, optional
        Grid nodes of the heater centres; default the nodes nearest ``(0.1, 0.3, ..., 0.9) n``.
    heater_sigma : float
        Width of each Gaussian heater [m].
    heater_peak : float
        Peak heating rate per unit input [F/s].
    sensor_nodes : sequence of int, optional
        Grid nodes read by the sensors; default the heater nodes.
    disturbance_channels : int
        ``n_w``, disturbance channels of a distributed heat-flux field (0, the default: none,
        and the process noise enters at the heaters). Channel ``i`` is a Gaussian of width
        ``disturbance_sigma`` and peak ``disturbance_peak`` [F/s per unit] centred at
        ``(i + 1/2) L / n_w``, between the heaters rather than at them; ``step(x, u, k, w)``
        adds ``sum_i d_i(x) w_i`` to the right-hand side as the heaters' term.
    disturbance_sigma, disturbance_peak : float
        Width [m] and peak [F/s] of each disturbance channel's profile.
    initial_profiles : int
        ``r_0`` smooth random initial profiles (0, the default: none): the model then offers
        ``initial_spread() -> F (n_x, r_0)``, ``F[:, i] = initial_profile_std cos((i + 1/2) pi x / L)``
        (the slab's own modes: insulated at 0, fixed at L), for ``noise.initial_cov: model``.
    initial_profile_std : float
        Standard deviation [F] of each profile's amplitude.

    Attributes
    ----------
    coords : ndarray
        ``(n_x,)`` grid positions [m]; with ``coords_unit``, ``state_name``, ``state_unit`` and
        ``input_name`` the optional metadata of the plugin interface (labels of plots and artifacts).
    """

    state_name = "temperature"
    state_unit = "°F"
    input_name = "heater input"
    coords_unit = "m"

    def __init__(
        self,
        n: int = 100,
        length: float = 0.6,
        dt: float = 0.25,
        T_initial: float = 100.0,
        T_right: float = 150.0,
        K0: float = 1.5e-3,
        K_x: float = 0.5,
        K_T: float = 0.6,
        T_ref: float = 100.0,
        T_scale: float = 50.0,
        K_floor: float = 0.2,
        eta: float = 0.005,
        heater_nodes: Sequence[int] | None = None,
        heater_sigma: float = 0.02,
        heater_peak: float = 4.0,
        sensor_nodes: Sequence[int] | None = None,
        disturbance_channels: int = 0,
        disturbance_sigma: float = 0.05,
        disturbance_peak: float = 1.0,
        initial_profiles: int = 0,
        initial_profile_std: float = 5.0,
    ) -> None:
        set_heat_physics(self, n=n, length=length, dt=dt, T_initial=T_initial, T_right=T_right, K0=K0, K_x=K_x,
                         K_T=K_T, T_ref=T_ref, T_scale=T_scale, K_floor=K_floor, eta=eta,
                         heater_sigma=heater_sigma, heater_peak=heater_peak)

        self.dx = self.length / self.n
        self.coords = np.arange(self.n) * self.dx
        if heater_nodes is None:
            heater_nodes = [int(round(f * self.n)) for f in (0.1, 0.3, 0.5, 0.7, 0.9)]
        self.heater_nodes = self._nodes("heater_nodes", heater_nodes)
        self.sensor_nodes = self._nodes("sensor_nodes", self.heater_nodes if sensor_nodes is None else sensor_nodes)

        self.n_x = self.n
        self.n_u = len(self.heater_nodes)
        self.n_y = len(self.sensor_nodes)
        centres = self.coords[self.heater_nodes]
        # (n_x, n_u): heating rate at each node per unit of each input.
        self.heater_profile = self.heater_peak * np.exp(
            -0.5 * ((self.coords[:, None] - centres[None, :]) / self.heater_sigma) ** 2
        )
        self._K_space = self.K0 * (1.0 + self.K_x * self.coords / self.length)
        self.input_names = [f"heater@{c:.3f}m" for c in centres]
        self.output_names = [f"T@{self.coords[i]:.3f}m" for i in self.sensor_nodes]
        self.u_lower = np.zeros(self.n_u)
        self.u_upper = np.full(self.n_u, 20.0)
        self._disturbances(disturbance_channels, disturbance_sigma, disturbance_peak)
        self._initial_profiles(initial_profiles, initial_profile_std)

    def _initial_profiles(self, r_0: object, std: object) -> None:
        """The optional ``initial_spread`` (only with ``initial_profiles > 0``: a model without
        it has no such method, as the plugin interface's optional methods)."""
        if isinstance(r_0, bool) or not isinstance(r_0, (int, np.integer)) or r_0 < 0:
            raise ModelError(f"model.params.initial_profiles: expected a non-negative integer, got {r_0!r}")
        if isinstance(std, bool) or not isinstance(std, (int, float)) or not np.isfinite(std) or std <= 0:
            raise ModelError(f"model.params.initial_profile_std: expected a positive number, got {std!r}")
        if r_0:
            modes = (np.arange(int(r_0)) + 0.5) * np.pi / self.length
            self._spread = float(std) * np.cos(self.coords[:, None] * modes[None, :])
            self.initial_spread = self._initial_spread

    def _initial_spread(self) -> np.ndarray:
        """``F (n_x, r_0)``: ``Sigma_0 = F F'`` (``initial_profiles``)."""
        return self._spread.copy()

    def _disturbances(self, n_w: object, sigma: object, peak: object) -> None:
        """``n_w`` and the profiles ``(n_x, n_u + n_w)`` of heaters and disturbance channels."""
        if isinstance(n_w, bool) or not isinstance(n_w, (int, np.integer)) or n_w < 0:
            raise ModelError(f"model.params.disturbance_channels: expected a non-negative integer, got {n_w!r}")
        for name, value in (("disturbance_sigma", sigma), ("disturbance_peak", peak)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value <= 0:
                raise ModelError(f"model.params.{name}: expected a positive number, got {value!r}")
        self.n_w = int(n_w) if n_w else None
        if self.n_w is None:
            self._profiles = None
            return
        centres = (np.arange(self.n_w) + 0.5) * self.length / self.n_w
        field = float(peak) * np.exp(-0.5 * ((self.coords[:, None] - centres[None, :]) / float(sigma)) ** 2)
        self.disturbance_profile = field
        self._profiles = np.ascontiguousarray(np.concatenate([self.heater_profile, field], axis=1))

    def _nodes(self, name: str, nodes: Sequence[int]) -> np.ndarray:
        if isinstance(nodes, (str, bytes)) or not hasattr(nodes, "__iter__"):
            raise ModelError(f"model.params.{name}: expected a list of grid indices, got {nodes!r}")
        arr = np.asarray(list(nodes))
        if arr.ndim != 1 or arr.size == 0 or not np.issubdtype(arr.dtype, np.integer):
            raise ModelError(f"model.params.{name}: expected a non-empty list of grid indices, got {list(nodes)!r}")
        if (arr < 0).any() or (arr >= self.n).any():
            raise ModelError(f"model.params.{name}: indices must be in 0..{self.n - 1}, got {arr.tolist()}")
        return arr.astype(int)

    # -- the black box -------------------------------------------------------------------

    def initial_state(self) -> np.ndarray:
        """``(n_x,)`` uniform initial temperature."""
        return np.full(self.n_x, self.T_initial)

    def diffusivity(self, T: np.ndarray) -> np.ndarray:
        """``K(x, T)``, ``(B, n_x)`` for ``T`` of shape ``(B, n_x)``."""
        factor = np.maximum(self.K_floor, 1.0 + self.K_T * (T - self.T_ref) / self.T_scale)
        return self._K_space * factor

    def step(self, x: np.ndarray, u: np.ndarray, k: int, w: np.ndarray | None = None) -> np.ndarray:
        """One backward-Euler step: ``(B, n_x), (B, n_u) -> (B, n_x)``, by the kernel in force;
        ``w (B, n_w)`` the disturbance (``disturbance_channels``), None for none."""
        check_step_args("heat1d", x, u, self.n_x, self.n_u)
        if w is not None:
            if self.n_w is None:
                raise ModelError("heat1d: step was given w, but the model has no disturbance channels")
            if np.shape(w) != (np.shape(x)[0], self.n_w):
                raise ModelError(f"heat1d: step expects w (B, {self.n_w}), got {np.shape(w)}")
            # the disturbance enters as heaters of its own: one sum over [u, w] and their profiles
            return self._STEPS[tridiag.kernel()](self, x, np.concatenate([u, w], axis=1), k, self._profiles)
        return self._STEPS[tridiag.kernel()](self, x, u, k)

    def _step_numba(self, x: np.ndarray, u: np.ndarray, k: int, profile: np.ndarray | None = None) -> np.ndarray:
        """The compiled step: one call of :func:`_sweep_rows` over all rollouts (``profile``: the
        input profiles of ``u``'s columns, default the heaters')."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        u = np.ascontiguousarray(u, dtype=np.float64)
        profile = self.heater_profile if profile is None else profile
        B, n = x.shape
        out = self._outputs.empty((B, n))   # written whole by the kernel (buffers.py)
        kernel = tridiag.compiled(_sweep_rows)

        def rows(lo: int, hi: int) -> None:
            # workspace of the block of rollouts swept together (see _sweep_rows): O(n), not O(B n)
            work = np.empty((3 * n + u.shape[1], max(1, min(hi - lo, tridiag.lanes_for(n, 3)))))
            kernel(x[lo:hi], u[lo:hi], self._K_space, profile, self.dt / self.dx**2, 1.0 + self.eta * self.dt,
                   self.K_floor, self.K_T, self.T_ref, self.T_scale, self.dt, self.T_right, out[lo:hi], work)

        threads.over_ranges(rows, B, self.n_x)   # split by rows for a large batch: the same bits
        return out

    def _step_lapack(self, x: np.ndarray, u: np.ndarray, k: int, profile: np.ndarray | None = None) -> np.ndarray:
        """The numpy/LAPACK reference step.

        Large batches are cut into blocks of rollouts that fit in cache (the solve streams
        through ~10 state-sized temporaries; ~2.5x faster than one sweep over 10^6 unknowns).
        """
        if profile is not None:
            return in_row_blocks(lambda xb, ub, kb: self._step_block(xb, ub, kb, profile), x, u, k,
                                 max(1, self._BLOCK_UNKNOWNS // self.n_x))
        return in_row_blocks(self._step_block, x, u, k, max(1, self._BLOCK_UNKNOWNS // self.n_x))

    _BLOCK_UNKNOWNS = 1 << 16

    def _system(self, x: np.ndarray, u: np.ndarray, profile: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
        """The rows of the backward-Euler systems, ``lower, diag, upper, rhs``, each ``(B, n)``
        (:func:`.tridiag.solve_rows`'s convention; ``lower[:, 0] = upper[:, -1] = 0`` for the stack)."""
        r = (self.dt / self.dx**2) * self.diffusivity(x)
        diag = (1.0 + self.eta * self.dt) + 2.0 * r
        lower = -r                   # coefficient of T_{i-1} in row i
        upper = -r                   # coefficient of T_{i+1} in row i (a second array)
        upper[:, 0] *= 2.0           # ghost node T_{-1} = T_1 (insulated end)
        lower[:, 0] = 0.0            # no coupling between the blocks of different rollouts
        upper[:, -1] = 0.0
        # Sum over the few heaters elementwise (not a BLAS matmul, whose kernels depend on the
        # batch size): each rollout's bits are independent of the batch it is stepped in.
        rhs = x.copy()
        profile = self.heater_profile if profile is None else profile
        for i in range(u.shape[1]):
            rhs += (self.dt * u[:, i : i + 1]) * profile[:, i]
        rhs[:, -1] += r[:, -1] * self.T_right
        return lower, diag, upper, rhs

    def _step_block(self, x: np.ndarray, u: np.ndarray, k: int, profile: np.ndarray | None = None) -> np.ndarray:
        B, n = x.shape
        lower, diag, upper, rhs = self._system(x, u, profile)
        _, _, _, sol, info = lapack.dgtsv(
            lower.ravel()[1:], diag.ravel(), upper.ravel()[:-1], rhs.ravel(),
            overwrite_dl=1, overwrite_d=1, overwrite_du=1, overwrite_b=1,
        )
        if info != 0:  # cannot happen for K >= 0 (the matrix is diagonally dominant)
            raise ModelError(f"heat1d: tridiagonal solve failed at k={k} (LAPACK info {info})")
        return sol.reshape(B, n)

    _STEPS = {"numba": _step_numba, "lapack": _step_lapack}  # keyed by tridiag.KERNELS

    def observe(self, x: np.ndarray) -> np.ndarray:
        """Sensor temperatures, ``(B, n_x) -> (B, n_y)``."""
        return x[:, self.sensor_nodes]

    def performance(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Performance outputs ``z = `` the sensor temperatures (noise-free), ``(B, n_x), (B, n_u)
        -> (B, n_y)``: a task may weigh them against a reference (``cost.performance_*``)."""
        return x[:, self.sensor_nodes]

    def default_cost(self) -> dict:
        """The paper's task: 150 F everywhere by 37.5 s, held until the end, heaters in [0, 20]."""
        return {
            "target": 150.0,
            "hold_start": 37.5,
            "transient_weight": 0.01,
            "hold_weight": 1.0,
            "control_weight": 0.01,
            "covariance_weight": 0.1,
            "u_lower": 0.0,
            "u_upper": 20.0,
            "band": 3.0,
        }


def _sweep_rows(x, u, K_space, heater, c_r, c_diag, K_floor, K_T, T_ref, T_scale, dt, T_right, out, work):  # pragma: no cover - compiled by numba
    """The numba kernel of :meth:`Heat1D.step`: ``x (B, n), u (B, n_u) -> out (B, n)``.

    For a block of rollouts, one lane each, a forward pass builds node ``i``'s row of the system
    (``r = dt/dx^2 K(x, T_old)``, the heater sum, the Dirichlet term) and eliminates it at once,
    then a back-substitution. The operations and their order are those of
    ``Heat1D._step_block`` followed by ``dgtsv`` where it does not pivot (``tridiag`` has the
    formulas); every lane runs the same scalar IEEE sequence, so a rollout's bits do not depend
    on the batch.
    ``work`` is ``(3 n + n_u, lanes)``; its rows: ``[0, n)`` ``T_old``, then the right-hand side,
    then ``b'``, then ``T_new``; ``[n, 2n)`` ``d'``; ``[2n, 3n)`` ``r``; ``[3n, 3n + n_u)`` ``dt u``.
    """
    B, n = x.shape
    n_u = u.shape[1]
    lanes = work.shape[1]
    for b0 in range(0, B, lanes):
        m = min(lanes, B - b0)
        for g in range(m):
            for i in range(n):
                work[i, g] = x[b0 + g, i]
            for j in range(n_u):
                work[3 * n + j, g] = dt * u[b0 + g, j]
        for i in range(n):
            K_i = K_space[i]
            for g in range(m):
                factor = 1.0 + K_T * (work[i, g] - T_ref) / T_scale
                work[2 * n + i, g] = c_r * (K_i * (K_floor if factor < K_floor else factor))  # nan stays nan
            for j in range(n_u):
                h = heater[i, j]
                for g in range(m):
                    work[i, g] += work[3 * n + j, g] * h
            if i == n - 1:
                for g in range(m):
                    work[i, g] += work[2 * n + i, g] * T_right
            if i == 0:
                for g in range(m):
                    work[n, g] = c_diag + 2.0 * work[2 * n, g]
            else:
                ghost = 2.0 if i == 1 else 1.0  # upper_0 = -2 r_0 (ghost node T_{-1} = T_1)
                for g in range(m):
                    r = work[2 * n + i, g]
                    fact = -r / work[n + i - 1, g]
                    work[n + i, g] = (c_diag + 2.0 * r) - fact * -(ghost * work[2 * n + i - 1, g])
                    work[i, g] = work[i, g] - fact * work[i - 1, g]
        for g in range(m):
            work[n - 1, g] = work[n - 1, g] / work[2 * n - 1, g]
        for i in range(n - 2, -1, -1):
            ghost = 2.0 if i == 0 else 1.0
            for g in range(m):
                work[i, g] = (work[i, g] - -(ghost * work[2 * n + i, g]) * work[i + 1, g]) / work[n + i, g]
        for g in range(m):
            for i in range(n):
                out[b0 + g, i] = work[i, g]
    return out
