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
:func:`_douglas3_rollouts`) builds and eliminates every system as it goes, one rollout at a time,
in two passes over the cube (x sweep, y sweep and the z sweep's elimination plane by plane, then
the z sweep's back substitution) with two state-sized workspaces (``r dx^2/dy^2`` and the z
sweep's pivots) and a few planes, instead of ~10 state-sized temporaries. It runs the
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
from ..numerics import buffers, threads
from . import tridiag

__all__ = ["Heat3D"]


class Heat3D(buffers.RecycledArrays):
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
        """The compiled step: :func:`_douglas3_rollouts` over the rollouts, split by rows over
        threads for a large batch (:mod:`.threads`: the same bits)."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        u = np.ascontiguousarray(u, dtype=np.float64)
        B, n = x.shape[0], self.n
        n_columns = len(self._columns)
        out = self._outputs.empty((B, n, n, n))   # written whole by the kernel (buffers.py)
        x4 = x.reshape(B, n, n, n)
        kernel = tridiag.compiled(_douglas3_rollouts)

        def rows(lo: int, hi: int) -> None:   # rollouts lo..hi-1, on a workspace of their own
            kernel(
                x4[lo:hi], u[lo:hi], self._K_space, self._column_gx, self._gyz, self._column_order,
                self._column_starts, self.dt / self.dx**2, self.dx**2 / self.dy**2, 1.0 + self.eta * self.dt,
                self.K_floor, self.K_T, self.T_ref, self.T_scale, self.dt, self.T_right, out[lo:hi],
                *(self._workspace(shape) for shape in ((n_columns, n, n), (n, n, n), (n, n, n), (3, n, n), (3, n, n))),
            )

        threads.over_ranges(rows, B, self.n_x)
        return out.reshape(B, self.n_x)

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
                       dt, T_right, out, P, RY, DZ, plane, tplane):  # pragma: no cover - compiled by numba
    """The numba kernel of :meth:`Heat3D.step`: ``x (B, n, n, n), u (B, n_u) -> out (B, n, n, n)``.

    One rollout at a time, the three sweeps of :meth:`Heat3D._step_block` with each node's
    operations in the reference's order, each tridiagonal system built as it is eliminated (Thomas:
    ``dgtsv`` without pivoting). Two passes over the cube per rollout, every inner loop over ``x``
    (contiguous) or over the ``n`` rows of a transposed plane, i.e. over independent systems (the
    loops LLVM vectorizes):

    - forward, plane by plane ``l``: the x sweep's coefficients and right-hand side on the plane
      (the diffusivity once per node: ``r dx^2/dy^2`` goes to ``RY`` for the y and z sweeps),
      transposed so that the elimination along ``x`` runs over the plane's ``n`` rows at once, and
      ``T1 - dt A_y T^n`` transposed back into ``out``; the y sweep on the plane, in place, its
      back substitution giving ``T2 - dt A_z T^n`` row by row, and on each such row the forward
      elimination of the z sweep (its ``d'`` to ``DZ``), which needs the plane below only;
    - backward, planes ``l = n-1 .. 0``: the z sweep's back substitution, in place.

    A node's arithmetic is the same scalar IEEE sequence whatever its place in a loop, so a
    rollout's bits depend on it alone (and equal the reference solved by compiled Thomas).

    Workspace: ``P (n_columns, n, n)`` the heater sums over ``(z, y)`` of each column of heaters;
    ``RY, DZ (n, n, n)`` ``r dx^2/dy^2`` and the z sweep's ``d'``; ``plane (3, n, n)`` indexed
    ``[j, i]``: ``r = dt/dx^2 K``, the right-hand side, ``dt A_y T^n`` (then the y sweep's ``d'``
    in the first); ``tplane (3, n, n)`` indexed ``[i, j]``: ``r``, ``b'`` (then ``T1``) and ``d'``
    of the x sweep.
    """
    B, n = x.shape[0], x.shape[1]
    n_columns = starts.shape[0] - 1
    rP, wP, AP = plane[0], plane[1], plane[2]
    rT, wT, dT = tplane[0], tplane[1], tplane[2]
    dy = rP   # the y sweep's d' (rP is spent once transposed)
    for b in range(B):
        xb, ob = x[b], out[b]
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
        for l in range(n):
            l_lo = 1 if l == 0 else l - 1              # ghost planes mirrored at z = 0 and z = L
            l_hi = n - 2 if l == n - 1 else l + 1
            # x sweep, coefficients: (I - dt A_x) T1 = T^n + dt (A_y T^n + A_z T^n + g). With
            # mirrored ghosts, (T[m-1] + T[m+1]) - 2 T[m] is the reference's edge formula
            # 2 (T[1] - T[0]) bitwise (doubling is exact).
            for j in range(n):
                j_lo = 1 if j == 0 else j - 1
                j_hi = n - 2 if j == n - 1 else j + 1
                row, row_s, row_n = xb[l, j], xb[l, j_lo], xb[l, j_hi]
                row_lo, row_hi = xb[l_lo, j], xb[l_hi, j]
                ry_row, r_row, w_row, A_row = RY[l, j], rP[j], wP[j], AP[j]
                for i in range(n):
                    T = row[i]
                    factor = 1.0 + K_T * (T - T_ref) / T_scale
                    rr = c_r * (K_space[i] * (K_floor if factor < K_floor else factor))  # nan stays nan
                    ryz = rr * c_y
                    Ay = ((row_s[i] + row_n[i]) - 2.0 * T) * ryz
                    Az = ((row_lo[i] + row_hi[i]) - 2.0 * T) * ryz
                    ry_row[i] = ryz
                    r_row[i] = rr
                    A_row[i] = Ay
                    w_row[i] = (T + Ay) + Az
                for c in range(n_columns):
                    p = P[c, l, j]
                    h = gx[c]
                    for i in range(n):
                        w_row[i] += p * h[i]
                w_row[n - 1] += r_row[n - 1] * T_right
            # Transpose r and the right-hand side: the x sweep's systems become the columns.
            for i in range(n):
                for j in range(n):
                    rT[i, j] = rP[j, i]
                    wT[i, j] = wP[j, i]
            # x sweep, elimination over the plane's rows at once (upper_0 = -2 r_0: ghost at x = 0).
            for j in range(n):
                dT[0, j] = c_diag + 2.0 * rT[0, j]
            for i in range(1, n):
                ghost = 2.0 if i == 1 else 1.0
                for j in range(n):
                    rr = rT[i, j]
                    fact = -rr / dT[i - 1, j]
                    dT[i, j] = (c_diag + 2.0 * rr) - fact * -(ghost * rT[i - 1, j])
                    wT[i, j] = wT[i, j] - fact * wT[i - 1, j]
            for j in range(n):
                wT[n - 1, j] = wT[n - 1, j] / dT[n - 1, j]
            for i in range(n - 2, -1, -1):
                ghost = 2.0 if i == 0 else 1.0
                for j in range(n):
                    wT[i, j] = (wT[i, j] - -(ghost * rT[i, j]) * wT[i + 1, j]) / dT[i, j]
            # T1 - dt A_y T^n, transposed back into out.
            op = ob[l]
            for j in range(n):
                for i in range(n):
                    op[j, i] = wT[i, j] - AP[j, i]
            # y sweep on the plane, in place: (I - dt A_y) T2 = T1 - dt A_y T^n.
            ry = RY[l]
            for i in range(n):
                dy[0, i] = 2.0 * ry[0, i] + 1.0
            for j in range(1, n):
                lo = 2.0 if j == n - 1 else 1.0   # lower_{n-1} = -2 r_y (ghost row at y = L)
                up = 2.0 if j == 1 else 1.0       # upper_0 = -2 r_y (ghost row at y = 0)
                row, prev, r_row, r_prev, d_row, d_prev = op[j], op[j - 1], ry[j], ry[j - 1], dy[j], dy[j - 1]
                for i in range(n):
                    rr = r_row[i]
                    fact = -(lo * rr) / d_prev[i]
                    d_row[i] = (2.0 * rr + 1.0) - fact * -(up * r_prev[i])
                    row[i] = row[i] - fact * prev[i]
            # Back substitution row by row (T2 kept in s, the plane's last row of wT), each row
            # then made T2 - dt A_z T^n and eliminated in z against the plane below.
            s = wT[n - 1]
            for j in range(n - 1, -1, -1):
                up = 2.0 if j == 0 else 1.0
                row, r_row, d_row = op[j], ry[j], dy[j]
                if j == n - 1:
                    for i in range(n):
                        s[i] = row[i] / d_row[i]
                else:
                    for i in range(n):
                        s[i] = (row[i] - -(up * r_row[i]) * s[i]) / d_row[i]
                T0, T_lo, T_hi = xb[l, j], xb[l_lo, j], xb[l_hi, j]
                dz_row = DZ[l, j]
                if l == 0:
                    for i in range(n):
                        row[i] = s[i] - ((T_lo[i] + T_hi[i]) - 2.0 * T0[i]) * r_row[i]
                        dz_row[i] = 2.0 * r_row[i] + 1.0
                else:
                    lo = 2.0 if l == n - 1 else 1.0
                    upz = 2.0 if l == 1 else 1.0
                    prev, rz_prev, dz_prev = ob[l - 1, j], RY[l - 1, j], DZ[l - 1, j]
                    for i in range(n):
                        v = s[i] - ((T_lo[i] + T_hi[i]) - 2.0 * T0[i]) * r_row[i]
                        rr = r_row[i]
                        fact = -(lo * rr) / dz_prev[i]
                        dz_row[i] = (2.0 * rr + 1.0) - fact * -(upz * rz_prev[i])
                        row[i] = v - fact * prev[i]
        # z sweep, back substitution: T^{n+1}, planes n-1 .. 0 in place.
        for j in range(n):
            row, d_row = ob[n - 1, j], DZ[n - 1, j]
            for i in range(n):
                row[i] = row[i] / d_row[i]
        for l in range(n - 2, -1, -1):
            up = 2.0 if l == 0 else 1.0
            for j in range(n):
                row, below, r_row, d_row = ob[l, j], ob[l + 1, j], RY[l, j], DZ[l, j]
                for i in range(n):
                    row[i] = (row[i] - -(up * r_row[i]) * below[i]) / d_row[i]
    return out
