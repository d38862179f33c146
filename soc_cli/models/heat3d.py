"""The heat1d/heat2d physics in a cube, batched over rollouts.

``dT/dt = K(x, y, z, T) (T_xx + T_yy + T_zz) - eta T + sum_i b_i(x, y, z) u_i`` on ``[0, L]^3``
with ``K = K0 (1 + K_x x/L) max(K_floor, 1 + K_T (T - T_ref)/T_scale)``; ``T = T_right`` on the
face ``x = L`` (Dirichlet nodes, not states), zero normal derivative on the other five faces
(ghost nodes mirrored about the face).

Grid. ``n`` points per side: ``x_i = i L/n`` (``i = 0..n-1``, as heat1d and heat2d; ``x = L`` is
the Dirichlet plane), ``y_j = j L/(n-1)`` and ``z_l = l L/(n-1)`` (``j, l = 0..n-1``: the
insulated faces are nodes, so the grid is mirror-symmetric in ``y`` and ``z``). State
``T[l, j, i]`` is ``x[(l n + j) n + i]``: the C order of a ``(n, n, n)`` array indexed
``[z, y, x]`` (``grid_shape``), ``x`` fastest.

Time stepping: the Douglas ADI scheme in three dimensions (Douglas-Rachford, theta = 1), with
``K`` lagged at the old temperature so that each step is linear, as heat2d. With
``A_x = K D_xx - eta``, ``A_y = K D_yy``, ``A_z = K D_zz`` (``K`` frozen at ``T^n``; ``g`` the
heaters and the Dirichlet face)::

    (I - dt A_x) T1      = T^n + dt (A_y T^n + A_z T^n + g)     tridiagonal solves along x
    (I - dt A_y) T2      = T1 - dt A_y T^n                      tridiagonal solves along y
    (I - dt A_z) T^{n+1} = T2 - dt A_z T^n                      tridiagonal solves along z

i.e. ``(I - dt A_x)(I - dt A_y)(I - dt A_z)(T^{n+1} - T^n) = dt (A T^n + g)``: backward Euler
plus the splitting terms ``[dt^2 (A_x A_y + A_x A_z + A_y A_z) - dt^3 A_x A_y A_z] (T^{n+1} - T^n)``,
so a steady state of the scheme is exactly one of the semi-discrete problem, and the scheme is
first order in ``dt`` (as heat1d's backward Euler and heat2d's Douglas; the lagged ``K`` makes
any scheme first order).

Why this scheme. It is heat2d's, one sweep more: unconditionally stable, steady states exact,
and each step is three sets of independent tridiagonal systems (``B n^2`` systems of size ``n``
each), batched like heat1d's and heat2d's. For constant ``K`` its Fourier factor is
``G = 1 - (a_x + a_y + a_z) / ((1 + a_x)(1 + a_y)(1 + a_z))`` (``a = -dt lambda >= 0``), whose
numerator-over-denominator form ``(1 + a_x a_y + a_x a_z + a_y a_z + a_x a_y a_z) / prod(1 + a)``
lies in (0, 1]: no ringing (Peaceman-Rachford's factor tends to -1 for stiff modes; its 3-D
version is not even unconditionally stable), and a mode stiff in one direction only is damped
as by backward Euler. With a variable ``K`` the three operators do not commute and this is not a
proof; stability is tested instead (rough data at stiff steps relaxes to the Dirichlet
temperature). The alternatives: locally one-dimensional backward Euler (the three sweeps without
the explicit terms) is monotone but has an ``O(dt)`` error in its steady states; backward
Euler itself needs a 3-D sparse solve per step, not batched tridiagonal sweeps.

The weak spot is Douglas', stronger in 3-D: modes stiff in two directions decay by ``~1 - 2/a``
per step, in all three (checkerboards) by only ``~1 - 3/a^2`` (``a = 4 dt K / dx^2``), where the
PDE removes them at once. So per-node white noise in the initial state survives at stiff steps
(``configs/heat3d_100.yaml`` starts from a known state for that reason, as heat2d_1000); the
heaters' smooth fields are not affected. Neither is the scheme monotone on data rough in all
directions (see heat2d's module docstring).

Each sweep is ``B n^2`` independent tridiagonal systems of size ``n``. Two kernels step them
(:mod:`.tridiag` says which is in force, ``SOC_KERNEL``). The numpy reference
(:meth:`Heat3D._step_block`) builds the coefficients as state-sized arrays and solves each
sweep's systems by :func:`.tridiag.solve_rows` (the y and z sweeps on transposed layouts): under
``lapack`` one ``gtsv`` call on the block-diagonal stack. The compiled step (numba,
:func:`_douglas3_rollouts`) builds and eliminates every system in place, one rollout at a time,
with ``O(n)`` workspace per block of rows instead of ~10 state-sized temporaries. It runs the
reference's operations in the same order with Thomas elimination (``gtsv`` without its
pivoting): bitwise the reference solved by ``tridiag``'s compiled Thomas, to rounding the LAPACK
reference where ``gtsv`` swaps rows. In both, each rollout's bits do not depend on the batch.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from ..errors import ModelError
from ..numerics.batching import in_row_blocks
from ._physics import set_heat_physics
from .checked import check_step_args
from . import tridiag

__all__ = ["Heat3D"]


class Heat3D:
    """3-D nonlinear heat cube with Gaussian heaters and point sensors.

    Parameters
    ----------
    n : int
        Points per side (``n_x = n^3``); ``x_i = i L/n``, ``y_j = j L/(n-1)``, ``z_l = l L/(n-1)``.
    length : float
        Side ``L`` of the cube [m].
    dt : float
        Time step [s].
    T_initial, T_right : float
        Initial temperature and the fixed temperature on the face ``x = L`` [F].
    K0, K_x, K_T, T_ref, T_scale, K_floor : float
        Diffusivity ``K = K0 (1 + K_x x/L) max(K_floor, 1 + K_T (T - T_ref)/T_scale)`` [m^2/s].
    eta : float
        Loss coefficient [1/s].
    heaters_per_side : int, optional
        ``m``: an ``m x m x m`` grid of heaters centred at the nodes nearest ``(2a+1)/(2m)`` of
        the side along each axis (default 2: at 1/4 and 3/4, eight heaters, one per octant).
        Not with ``heater_nodes``.
    heater_nodes : sequence of (ix, iy, iz) triples, optional
        Grid nodes of the heater centres, instead of ``heaters_per_side``.
    heater_sigma : float
        Width of each Gaussian heater [m]. The default 0.15 m (the 2 x 2 x 2 heaters are 0.3 m
        apart) spreads each input's noise (a narrower heater kicks its node harder per unit of
        noise). No width makes eight Gaussians flat: the best steady field at 150 F (least squares
        over the inputs, n = 20) is off by up to ~1.6 F, in the corners of the insulated face
        ``x = 0`` where three insulated faces meet, whatever the width in 0.08 .. 0.15 m.
    heater_peak : float
        Peak heating rate per unit input [F/s]. The default 1.5 F/s gives the default heaters
        ~1.8 F/s of cube-mean heating per unit input (heat2d's plate: ~1.5 F/s): about 0.4 holds
        the cube at 150 F, and a few units heat it from 100 F in well under a minute.
    sensor_nodes : sequence of (ix, iy, iz) triples, optional
        Grid nodes read by the sensors; default the heater nodes.

    Inputs are ordered as ``heater_nodes`` (the default grid in C order:
    ``a = (az m + ay) m + ax``).
    """

    state_name = "temperature"
    state_unit = "°F"
    input_name = "heater input"
    coords_unit = "m"

    def __init__(
        self,
        n: int = 20,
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
        heaters_per_side: int | None = None,
        heater_nodes: Sequence[Sequence[int]] | None = None,
        heater_sigma: float = 0.15,
        heater_peak: float = 1.5,
        sensor_nodes: Sequence[Sequence[int]] | None = None,
    ) -> None:
        set_heat_physics(self, n=n, length=length, dt=dt, T_initial=T_initial, T_right=T_right, K0=K0, K_x=K_x,
                         K_T=K_T, T_ref=T_ref, T_scale=T_scale, K_floor=K_floor, eta=eta,
                         heater_sigma=heater_sigma, heater_peak=heater_peak)
        n = self.n
        self.dx = self.length / n
        self.dy = self.dz = self.length / (n - 1)   # one spacing: the y and z coefficients are the same numbers
        self.x_grid = np.arange(n) * self.dx
        self.y_grid = np.arange(n) * self.dy
        self.z_grid = np.arange(n) * self.dz
        self.grid_shape = (n, n, n)
        zz, yy, xx = np.meshgrid(self.z_grid, self.y_grid, self.x_grid, indexing="ij")
        self.coords = np.stack([xx.ravel(), yy.ravel(), zz.ravel()], axis=1)  # (n_x, 3): (x, y, z) of state (l n + j) n + i
        del xx, yy, zz

        if heater_nodes is not None and heaters_per_side is not None:
            raise ModelError("model.params.heater_nodes: give either heater_nodes or heaters_per_side, not both")
        if heater_nodes is None:
            m = 2 if heaters_per_side is None else heaters_per_side
            if isinstance(m, bool) or not isinstance(m, (int, np.integer)) or not 1 <= m <= n:
                raise ModelError(f"model.params.heaters_per_side: must be an integer in 1..{n}, got {m!r}")
            heater_nodes = self._default_nodes(int(m))
        self.heater_nodes = self._nodes("heater_nodes", heater_nodes)
        self.sensor_nodes = self._nodes("sensor_nodes", self.heater_nodes if sensor_nodes is None else sensor_nodes)
        s = self.sensor_nodes
        self._sensor_index = (s[:, 2] * n + s[:, 1]) * n + s[:, 0]

        self.n_x = n**3
        self.n_u = len(self.heater_nodes)
        self.n_y = len(self.sensor_nodes)
        cx, cy, cz = (grid[self.heater_nodes[:, d]] for d, grid in enumerate((self.x_grid, self.y_grid, self.z_grid)))

        def gauss(grid, c):
            return np.exp(-0.5 * ((grid[None, :] - c[:, None]) / self.heater_sigma) ** 2)

        # Separable Gaussians: b_a(x, y, z) = gyz_a(y, z) gx_a(x), gyz_a = peak gz_a(z) gy_a(y):
        # (n_u, n, n) + (n_u, n) numbers, not n^3 per heater. Heaters in one x column (same ix)
        # share gx: their sum is one (n, n) map times gx per column of heaters.
        self._gx = gauss(self.x_grid, cx)
        self._gyz = np.ascontiguousarray((self.heater_peak * gauss(self.z_grid, cz))[:, :, None] * gauss(self.y_grid, cy)[:, None, :])
        self._columns = [np.flatnonzero(self.heater_nodes[:, 0] == ix) for ix in np.unique(self.heater_nodes[:, 0])]
        self._column_order = np.concatenate(self._columns)
        self._column_starts = np.cumsum([0] + [len(col) for col in self._columns])
        self._column_gx = np.ascontiguousarray(self._gx[[col[0] for col in self._columns]])
        self._K_space = self.K0 * (1.0 + self.K_x * self.x_grid / self.length)   # (n,) along x
        self.input_names = [f"heater@({a:.3f},{b:.3f},{c:.3f})m" for a, b, c in zip(cx, cy, cz)]
        self.output_names = ["T@({:.3f},{:.3f},{:.3f})m".format(*self.coords[i]) for i in self._sensor_index]
        self.u_lower = np.zeros(self.n_u)
        self.u_upper = np.full(self.n_u, 20.0)

    def _default_nodes(self, m: int) -> list[tuple[int, int, int]]:
        """Nodes nearest ``(2a+1)/(2m) L`` along each axis (heat2d's rule: ties up, integer
        arithmetic; the ``y`` and ``z`` indices mirrored so that the layout is symmetric in both)."""
        n, a = self.n, np.arange(m)
        ix = np.minimum(((2 * a + 1) * n + m) // (2 * m), n - 1)
        iy = ((2 * a + 1) * (n - 1) + m) // (2 * m)
        upper = a > (m - 1) / 2
        iy[upper] = (n - 1) - iy[m - 1 - a[upper]]
        return [(int(i), int(j), int(k)) for k in iy for j in iy for i in ix]

    def _nodes(self, name: str, nodes) -> np.ndarray:
        expected = f"model.params.{name}: expected a non-empty list of [ix, iy, iz] grid index triples"
        if isinstance(nodes, (str, bytes)) or not hasattr(nodes, "__iter__"):
            raise ModelError(f"{expected}, got {nodes!r}")
        triples = list(nodes)
        if not triples or any(isinstance(p, (str, bytes)) or not hasattr(p, "__len__") or len(p) != 3 for p in triples):
            raise ModelError(f"{expected}, got {nodes!r}")
        if any(isinstance(v, bool) or not isinstance(v, (int, np.integer)) for p in triples for v in p):
            raise ModelError(f"{expected}, got {nodes!r}")
        arr = np.array([[int(v) for v in p] for p in triples])
        if (arr < 0).any() or (arr >= self.n).any():
            raise ModelError(f"model.params.{name}: indices must be in 0..{self.n - 1}, got {arr.tolist()}")
        return arr

    # -- the black box -------------------------------------------------------------------

    def initial_state(self) -> np.ndarray:
        """``(n_x,)`` uniform initial temperature."""
        return np.full(self.n_x, self.T_initial)

    def diffusivity(self, T: np.ndarray) -> np.ndarray:
        """``K(x, y, z, T)``, ``(B, n_x)`` for ``T`` of shape ``(B, n_x)``."""
        factor = np.maximum(self.K_floor, 1.0 + self.K_T * (T - self.T_ref) / self.T_scale)
        return (factor.reshape(-1, self.n, self.n, self.n) * self._K_space).reshape(T.shape)

    def heater_profile(self, a: int) -> np.ndarray:
        """``(n_x,)`` heating rate [F/s] of heater ``a`` per unit input."""
        return (self._gyz[a][:, :, None] * self._gx[a][None, None, :]).ravel()

    def step(self, x: np.ndarray, u: np.ndarray, k: int) -> np.ndarray:
        """One 3-D Douglas ADI step: ``(B, n_x), (B, n_u) -> (B, n_x)``, by the kernel in force."""
        check_step_args("heat3d", x, u, self.n_x, self.n_u)
        return self._STEPS[tridiag.kernel()](self, x, u, k)

    def _step_numba(self, x: np.ndarray, u: np.ndarray, k: int) -> np.ndarray:
        """The compiled step: one call of :func:`_douglas3_rollouts` over all rollouts."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        u = np.ascontiguousarray(u, dtype=np.float64)
        B, n = x.shape[0], self.n
        lanes, width = self._numba_blocks()
        n_columns = len(self._columns)
        out = np.empty((B, n, n, n))
        tridiag.compiled(_douglas3_rollouts)(
            x.reshape(B, n, n, n), u, self._K_space, self._column_gx, self._gyz, self._column_order,
            self._column_starts, self.dt / self.dx**2, self.dx**2 / self.dy**2, 1.0 + self.eta * self.dt,
            self.K_floor, self.K_T, self.T_ref, self.T_scale, self.dt, self.T_right, out,
            np.empty((n_columns, n, n)), np.empty((n_columns, lanes)), np.empty((n, lanes + 2)),
            np.empty((2, n, lanes)), np.empty((4, n, lanes)), np.empty((2, n, width)),
        )
        return out.reshape(B, self.n_x)

    def _numba_blocks(self) -> tuple[int, int]:
        """Rows per block of the compiled x sweep (lanes) and columns per strip of its y and z
        sweeps. Any values give the same bits; these are for speed (heat2d's rule, for a
        workspace of 8 lane-major rows per node)."""
        n = self.n
        blocks = -(-n // tridiag.lanes_for(n, 8))
        lanes = -(-n // blocks)
        return lanes + (-lanes % 4), min(n, 256)

    def _step_lapack(self, x: np.ndarray, u: np.ndarray, k: int) -> np.ndarray:
        """The numpy reference step (its tridiagonal solves by :func:`.tridiag.solve_rows`), on
        blocks of rollouts of about ``2^16`` unknowns (a rollout larger than that is one block)."""
        x = np.asarray(x, dtype=np.float64)
        u = np.asarray(u, dtype=np.float64)
        return in_row_blocks(self._step_block, x, u, k, max(1, self._BLOCK_UNKNOWNS // self.n_x))

    _BLOCK_UNKNOWNS = 1 << 16

    @staticmethod
    def _second_difference(T: np.ndarray, axis: int) -> np.ndarray:
        """``T[m-1] + T[m+1] - 2 T[m]`` along ``axis`` with ghost nodes mirrored at both ends."""
        T = np.moveaxis(T, axis, 0)
        D = np.empty_like(T)
        D[1:-1] = (T[:-2] + T[2:]) - 2.0 * T[1:-1]
        D[0] = 2.0 * (T[1] - T[0])
        D[-1] = 2.0 * (T[-2] - T[-1])
        return np.moveaxis(D, 0, axis)

    def _sweep(self, rhs: np.ndarray, r: np.ndarray, axes: tuple[int, ...]) -> np.ndarray:
        """Solve ``(I - dt A) s = rhs`` along the last axis of the transposed layout ``axes``:
        ``diag = 1 + 2 r``, off-diagonals ``-r``, doubled at both mirrored ends."""
        B, n = rhs.shape[0], self.n
        rhs_t = np.ascontiguousarray(rhs.transpose(axes)).reshape(B * n * n, n)
        r_t = np.ascontiguousarray(r.transpose(axes)).reshape(B * n * n, n)
        upper = -r_t
        upper[:, 0] *= 2.0
        lower = -r_t
        lower[:, -1] *= 2.0
        diag = np.multiply(r_t, 2.0, out=r_t)
        diag += 1.0
        sol = tridiag.solve_rows(lower, diag, upper, rhs_t, out=rhs_t).reshape(rhs.transpose(axes).shape)
        return sol.transpose(np.argsort(axes))

    def _step_block(self, x: np.ndarray, u: np.ndarray, k: int) -> np.ndarray:
        B, n, dt = x.shape[0], self.n, self.dt
        T = x.reshape(B, n, n, n)                                   # [b, l (z), j (y), i (x)]
        rx = (dt / self.dx**2) * self.diffusivity(x).reshape(B, n, n, n)
        ry = rx * (self.dx**2 / self.dy**2)                         # = rz: dz == dy
        Ay = self._second_difference(T, 2)
        Ay *= ry
        Az = self._second_difference(T, 1)
        Az *= ry
        rhs = (T + Ay) + Az
        # The heaters elementwise (not a BLAS matmul, whose kernels depend on the batch size).
        for col in self._columns:
            profile = (dt * u[:, col[0], None, None]) * self._gyz[col[0]]          # (B, n, n) over (z, y)
            for a in col[1:]:
                profile += (dt * u[:, a, None, None]) * self._gyz[a]
            rhs += profile[:, :, :, None] * self._gx[col[0]]
        rhs[:, :, :, -1] += rx[:, :, :, -1] * self.T_right
        # x sweep: rows (b, l, j), ghost column T[..., -1] = T[..., 1] at x = 0, Dirichlet at x = L.
        upper = -rx
        upper[..., 0] *= 2.0
        diag = (1.0 + self.eta * dt) + 2.0 * rx
        lower = np.negative(rx, out=rx)
        T1 = tridiag.solve_rows(lower.reshape(-1, n), diag.reshape(-1, n), upper.reshape(-1, n),
                                rhs.reshape(-1, n), out=rhs.reshape(-1, n)).reshape(B, n, n, n)
        del lower, diag, upper, rx
        # y sweep on the layout [b, l, i, j], then z sweep on [b, j, i, l].
        T2 = self._sweep(T1 - Ay, ry, (0, 1, 3, 2))
        del T1, Ay
        T3 = self._sweep(T2 - Az, ry, (0, 2, 3, 1))
        return np.ascontiguousarray(T3).reshape(B, self.n_x)

    _STEPS = {"numba": _step_numba, "lapack": _step_lapack}  # keyed by tridiag.KERNELS

    def observe(self, x: np.ndarray) -> np.ndarray:
        """Sensor temperatures, ``(B, n_x) -> (B, n_y)``."""
        return x[:, self._sensor_index]

    def default_cost(self) -> dict:
        """heat2d's task: 150 F everywhere by ``hold_start``, held until the end, heaters in [0, 20]."""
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


def _douglas3_rollouts(x, u, K_space, gx, gyz, order, starts, c_r, c_y, c_diag, K_floor, K_T, T_ref, T_scale,
                       dt, T_right, out, P, Pb, Tb, Tz, xw, yw):  # pragma: no cover - compiled by numba
    """The numba kernel of :meth:`Heat3D.step`: ``x (B, n, n, n), u (B, n_u) -> out (B, n, n, n)``.

    One rollout at a time, the three sweeps of :meth:`Heat3D._step_block` with their operations in
    the same order, each tridiagonal system built as it is eliminated (Thomas: ``dgtsv`` without
    pivoting). The x sweep takes, in each z plane ``l``, a block of ``lanes`` rows ``j`` at a time,
    one row per lane of a lane-major workspace (heat2d's kernel: the eliminations of independent
    rows overlap), the last block padded with copies of valid rows whose results are dropped; it
    writes ``T1 - dt A_y T^n`` to ``out``. The y sweep runs down strips of ``width`` columns of each
    z plane, in place, and subtracts ``dt A_z T^n`` as it finishes a strip; the z sweep runs along
    ``l`` on strips of each y row, in place. A node's arithmetic is the same scalar IEEE sequence
    whatever its lane, block or strip, so a rollout's bits depend on it alone.

    Workspace: ``P (n_columns, n, n)`` the heater sums over ``(z, y)`` of each column of heaters,
    ``Pb (n_columns, lanes)`` their values on the block's rows; ``Tb (n, lanes + 2)`` the block's
    rows of ``T^n`` with a neighbour row in ``y`` on either side (mirrored at the faces);
    ``Tz (2, n, lanes)`` the rows below and above in ``z``; ``xw (4, n, lanes)``: ``r = dt/dx^2 K``,
    the right-hand side (then ``b'``, then ``T1``), ``d'`` (then ``T1 - dt A_y T^n``) and
    ``dt A_y T^n``; ``yw (2, n, width)``: ``r dx^2/dy^2`` and ``d'`` of the y and z sweeps.
    """
    B, n = x.shape[0], x.shape[1]
    n_columns = starts.shape[0] - 1
    lanes = Tb.shape[1] - 2
    width = yw.shape[2]
    r, w, d, A = xw[0], xw[1], xw[2], xw[3]
    Tlo, Thi = Tz[0], Tz[1]
    ry, dy = yw[0], yw[1]
    for b in range(B):
        # Heater sums over (z, y) per column of heaters, in the reference's order.
        for c in range(n_columns):
            a = order[starts[c]]
            s = dt * u[b, a]
            for l in range(n):
                for j in range(n):
                    P[c, l, j] = s * gyz[a, l, j]
            for q in range(starts[c] + 1, starts[c + 1]):
                a = order[q]
                s = dt * u[b, a]
                for l in range(n):
                    for j in range(n):
                        P[c, l, j] += s * gyz[a, l, j]
        # x sweep: (I - dt A_x) T1 = T^n + dt (A_y T^n + A_z T^n + g), plane l, rows j0 .. j0 + lanes - 1.
        for l in range(n):
            l_lo = 1 if l == 0 else l - 1              # ghost planes mirrored at z = 0 and z = L
            l_hi = n - 2 if l == n - 1 else l + 1
            for j0 in range(0, n, lanes):
                for g in range(lanes + 2):
                    jj = j0 - 1 + g
                    if jj < 0:
                        jj = 1                  # ghost row T[-1] = T[1] (y = 0)
                    elif jj == n:
                        jj = n - 2              # ghost row T[n] = T[n-2] (y = L)
                    elif jj > n:
                        jj = n - 1              # padding
                    row = x[b, l, jj]
                    for i in range(n):
                        Tb[i, g] = row[i]
                for g in range(lanes):
                    jj = min(j0 + g, n - 1)
                    row_lo, row_hi = x[b, l_lo, jj], x[b, l_hi, jj]
                    for i in range(n):
                        Tlo[i, g] = row_lo[i]
                        Thi[i, g] = row_hi[i]
                    for c in range(n_columns):
                        Pb[c, g] = P[c, l, jj]
                # With mirrored ghosts, (T[m-1] + T[m+1]) - 2 T[m] is the reference's edge formula
                # 2 (T[1] - T[0]) bitwise (doubling is exact).
                for i in range(n):
                    K_i = K_space[i]
                    for g in range(lanes):
                        T = Tb[i, g + 1]
                        factor = 1.0 + K_T * (T - T_ref) / T_scale
                        rr = c_r * (K_i * (K_floor if factor < K_floor else factor))  # nan stays nan
                        ryz = rr * c_y
                        Ay = ((Tb[i, g] + Tb[i, g + 2]) - 2.0 * T) * ryz
                        Az = ((Tlo[i, g] + Thi[i, g]) - 2.0 * T) * ryz
                        r[i, g] = rr
                        A[i, g] = Ay
                        w[i, g] = (T + Ay) + Az
                    for c in range(n_columns):
                        h = gx[c, i]
                        for g in range(lanes):
                            w[i, g] += Pb[c, g] * h
                for g in range(lanes):
                    w[n - 1, g] += r[n - 1, g] * T_right
                    d[0, g] = c_diag + 2.0 * r[0, g]
                for i in range(1, n):
                    ghost = 2.0 if i == 1 else 1.0  # upper_0 = -2 r_0 (ghost column at x = 0)
                    for g in range(lanes):
                        rr = r[i, g]
                        fact = -rr / d[i - 1, g]
                        d[i, g] = (c_diag + 2.0 * rr) - fact * -(ghost * r[i - 1, g])
                        w[i, g] = w[i, g] - fact * w[i - 1, g]
                # Back substitution; d' is spent as it goes and takes T1 - dt A_y T^n.
                for g in range(lanes):
                    s = w[n - 1, g] / d[n - 1, g]
                    w[n - 1, g] = s
                    d[n - 1, g] = s - A[n - 1, g]
                for i in range(n - 2, -1, -1):
                    ghost = 2.0 if i == 0 else 1.0
                    for g in range(lanes):
                        s = (w[i, g] - -(ghost * r[i, g]) * w[i + 1, g]) / d[i, g]
                        w[i, g] = s
                        d[i, g] = s - A[i, g]
                for g in range(min(lanes, n - j0)):
                    row = out[b, l, j0 + g]
                    for i in range(n):
                        row[i] = d[i, g]
        # y sweep: (I - dt A_y) T2 = T1 - dt A_y T^n, plane l, columns i0 .. i0 + q - 1, in place;
        # then out = T2 - dt A_z T^n on the strip.
        for l in range(n):
            l_lo = 1 if l == 0 else l - 1
            l_hi = n - 2 if l == n - 1 else l + 1
            for i0 in range(0, n, width):
                q = min(width, n - i0)
                K = K_space[i0:i0 + q]
                for j in range(n):
                    row = x[b, l, j, i0:i0 + q]
                    for t in range(q):
                        factor = 1.0 + K_T * (row[t] - T_ref) / T_scale
                        ry[j, t] = (c_r * (K[t] * (K_floor if factor < K_floor else factor))) * c_y
                for t in range(q):
                    dy[0, t] = 2.0 * ry[0, t] + 1.0
                for j in range(1, n):
                    lo = 2.0 if j == n - 1 else 1.0   # lower_{n-1} = -2 r_y (ghost row at y = L)
                    up = 2.0 if j == 1 else 1.0       # upper_0 = -2 r_y (ghost row at y = 0)
                    row, prev = out[b, l, j, i0:i0 + q], out[b, l, j - 1, i0:i0 + q]
                    for t in range(q):
                        rr = ry[j, t]
                        fact = -(lo * rr) / dy[j - 1, t]
                        dy[j, t] = (2.0 * rr + 1.0) - fact * -(up * ry[j - 1, t])
                        row[t] = row[t] - fact * prev[t]
                row = out[b, l, n - 1, i0:i0 + q]
                for t in range(q):
                    row[t] = row[t] / dy[n - 1, t]
                for j in range(n - 2, -1, -1):
                    up = 2.0 if j == 0 else 1.0
                    row, below = out[b, l, j, i0:i0 + q], out[b, l, j + 1, i0:i0 + q]
                    for t in range(q):
                        row[t] = (row[t] - -(up * ry[j, t]) * below[t]) / dy[j, t]
                for j in range(n):
                    row = out[b, l, j, i0:i0 + q]
                    T0, T_lo, T_hi = x[b, l, j, i0:i0 + q], x[b, l_lo, j, i0:i0 + q], x[b, l_hi, j, i0:i0 + q]
                    for t in range(q):
                        row[t] = row[t] - ((T_lo[t] + T_hi[t]) - 2.0 * T0[t]) * ry[j, t]
        # z sweep: (I - dt A_z) T^{n+1} = T2 - dt A_z T^n, row j, columns i0 .. i0 + q - 1, along l.
        for j in range(n):
            for i0 in range(0, n, width):
                q = min(width, n - i0)
                K = K_space[i0:i0 + q]
                for l in range(n):
                    row = x[b, l, j, i0:i0 + q]
                    for t in range(q):
                        factor = 1.0 + K_T * (row[t] - T_ref) / T_scale
                        ry[l, t] = (c_r * (K[t] * (K_floor if factor < K_floor else factor))) * c_y
                for t in range(q):
                    dy[0, t] = 2.0 * ry[0, t] + 1.0
                for l in range(1, n):
                    lo = 2.0 if l == n - 1 else 1.0
                    up = 2.0 if l == 1 else 1.0
                    row, prev = out[b, l, j, i0:i0 + q], out[b, l - 1, j, i0:i0 + q]
                    for t in range(q):
                        rr = ry[l, t]
                        fact = -(lo * rr) / dy[l - 1, t]
                        dy[l, t] = (2.0 * rr + 1.0) - fact * -(up * ry[l - 1, t])
                        row[t] = row[t] - fact * prev[t]
                row = out[b, n - 1, j, i0:i0 + q]
                for t in range(q):
                    row[t] = row[t] / dy[n - 1, t]
                for l in range(n - 2, -1, -1):
                    up = 2.0 if l == 0 else 1.0
                    row, below = out[b, l, j, i0:i0 + q], out[b, l + 1, j, i0:i0 + q]
                    for t in range(q):
                        row[t] = (row[t] - -(up * ry[l, t]) * below[t]) / dy[l, t]
    return out
