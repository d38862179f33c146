"""The heat1d physics on a square plate, batched over rollouts.

``dT/dt = K(x, y, T) (T_xx + T_yy) - eta T + sum_i b_i(x, y) u_i`` on ``[0, L] x [0, L]`` with
``K = K0 (1 + K_x x/L) max(K_floor, 1 + K_T (T - T_ref)/T_scale)``; ``T = T_right`` on ``x = L``
(Dirichlet nodes, not states), zero normal derivative on ``x = 0``, ``y = 0`` and ``y = L``
(ghost nodes mirrored about the edge).

Grid. ``n`` points per side: ``x_i = i L/n`` (``i = 0..n-1``, as heat1d; ``x = L`` is the
Dirichlet column) and ``y_j = j L/(n-1)`` (``j = 0..n-1``: both insulated edges are nodes, so
the grid is mirror-symmetric in ``y``, ``j <-> n-1-j``). State ``T[j, i]`` is ``x[j * n + i]``:
the C order of a ``(n, n)`` array whose rows are ``y`` and columns ``x`` (``grid_shape``).

Time stepping: the Douglas ADI scheme (Douglas-Rachford, theta = 1), with ``K`` lagged at the
old temperature so that each step is linear. With ``A_x = K D_xx - eta`` and ``A_y = K D_yy``
(``K`` frozen at ``T^n``; ``g`` the heaters and the Dirichlet edge)::

    (I - dt A_x) T*      = T^n + dt (A_y T^n + g)          tridiagonal solves along x
    (I - dt A_y) T^{n+1} = T* - dt A_y T^n                 tridiagonal solves along y

i.e. ``(I - dt A_x)(I - dt A_y) T^{n+1} = T^n + dt g + dt^2 A_x A_y T^n``: backward Euler plus
the splitting term ``dt^2 A_x A_y (T^{n+1} - T^n)``, so a steady state of the scheme is exactly
one of the semi-discrete problem and the scheme is first order in ``dt`` (as heat1d's backward
Euler; the lagged ``K`` makes any scheme first order without an extrapolation of ``K``).

Why Douglas and not Peaceman-Rachford. With a variable ``K(x, y)``, ``A_x`` and ``A_y`` do not
commute, but both are self-adjoint and negative semi-definite in the inner product weighted by
``1/K`` (and the half weights of the mirrored edges); then both schemes are unconditionally
stable for frozen ``K`` (Douglas' step is similar to ``(I + R_x R_y)/2``, Peaceman-Rachford's
to ``R_x R_y``, with ``R`` the Cayley transforms, contractions in that norm). Peaceman-Rachford
is second order only with ``K`` at the half step; with the lagged ``K`` both are first order.
Peaceman-Rachford damps the modes that are stiff in one direction by a factor near -1 per step,
and the steps are stiff here (``dt K / dx^2 ~ 10..25`` on the default 100 x 100 grid, ~10^3 at
n = 1000): it rings. Douglas' Fourier factor ``(1 + a_x a_y) / ((1 + a_x)(1 + a_y))`` lies in
(0, 1]: no ringing, and a mode stiff in one direction is damped as by backward Euler. Its weak
spot: modes stiff in both directions (checkerboards) decay by only ``~1 - 2/a`` per step
(``a = 4 dt K / dx^2``), where the PDE removes them at once.

Neither scheme is monotone: the ``dt^2 A_x A_y T^n`` term has negative stencil weights, so data
rough in both directions at ``dt K / dx^2 >> 1`` can overshoot (white noise in [0, 300] F on a
60 x 60 grid, nonlinear ``K``: [-206, 450] F after one step, where backward Euler stays within
[31, 134] F). Fields made by the heaters and the edge keep the maximum principle (tested), and
so did ~1 F white noise on the 100 F plate at n = 100 (a small contrast in ``K``). The monotone
alternative, locally one-dimensional backward Euler (the two sweeps without the ``A_y T^n``
terms), would trade this for an ``O(dt)`` error in the steady states.

Each half step is ``B * n`` independent tridiagonal systems of size ``n``. Two kernels step them
(:mod:`.tridiag` says which is in force, ``SOC_KERNEL``). The numpy reference builds the
coefficients as state-sized arrays and solves each half step's systems by
:func:`.tridiag.solve_rows` (the y sweep on the transposed layout): under ``lapack`` one ``gtsv``
call on the block-diagonal stack. The compiled step (numba, :func:`_douglas_rollouts`) builds and
eliminates every row's and column's system in one pass per rollout, with ``O(n)`` workspace per
block of rows and strip of columns instead of ~10 state-sized temporaries (~5x faster at n = 100
and 1000). It runs the reference's operations in the same order, with Thomas elimination (``gtsv``
without its pivoting): bitwise the reference solved by ``tridiag``'s compiled Thomas, and to
rounding the LAPACK reference where ``gtsv`` swaps rows (<= 0.4 eps times the sweeps' condition
numbers per step, measured on 0-300 F white noise: 1e-12 relative at n = 1000). In both, each
rollout's bits do not depend on the batch.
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

__all__ = ["Heat2D"]


def _solve_rows(lower: np.ndarray, diag: np.ndarray, upper: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Solve ``R`` independent tridiagonal systems of size ``n`` (rows of ``(R, n)`` arrays) by
    the kernel in force (:func:`.tridiag.solve_rows`: compiled Thomas, or one LAPACK ``gtsv``
    call on the block-diagonal stack); each row's bits depend on that row only. ``rhs`` is
    overwritten with the solution."""
    return tridiag.solve_rows(lower, diag, upper, rhs, out=rhs)


class Heat2D(buffers.RecycledArrays):
    """2-D nonlinear heat plate with Gaussian heaters and point sensors.

    Parameters
    ----------
    n : int
        Points per side (``n_x = n^2``); ``x_i = i L/n``, ``y_j = j L/(n-1)``.
    length : float
        Side ``L`` of the square plate [m].
    dt : float
        Time step [s].
    T_initial, T_right : float
        Initial temperature and the fixed temperature on the edge ``x = L`` [F].
    K0, K_x, K_T, T_ref, T_scale, K_floor : float
        Diffusivity ``K = K0 (1 + K_x x/L) max(K_floor, 1 + K_T (T - T_ref)/T_scale)`` [m^2/s].
    eta : float
        Loss coefficient [1/s].
    heaters_per_side : int, optional
        ``m``: an ``m x m`` grid of heaters centred at the nodes nearest ``(2a+1)/(2m)`` of the
        side in ``x`` and ``y`` (default 3: at 1/6, 1/2, 5/6). Not with ``heater_nodes``.
    heater_nodes : sequence of (ix, iy) pairs, optional
        Grid nodes of the heater centres, instead of ``heaters_per_side``.
    heater_sigma : float
        Width of each Gaussian heater [m]. The default 0.07 m (the 3 x 3 heaters are 0.2 m
        apart) lets them make a field flat to ~1 F at 150 F, and spreads each input's noise.
    heater_peak : float
        Peak heating rate per unit input [F/s]. The default 2 F/s gives the default heaters
        ~1.5 F/s of plate-mean heating per unit input (heat1d's slab: ~1.7 F/s): about 0.5 holds
        the plate at 150 F, and a few units heat it from 100 F in well under a minute.
    sensor_nodes : sequence of (ix, iy) pairs, optional
        Grid nodes read by the sensors; default the heater nodes.
    regions : mapping of name -> [x_lo, x_hi, y_lo, y_hi], optional
        Rectangles of the plate [m] offered as ``regions`` (masks of the nodes inside, edges
        included), which ``cost.state_weight`` may name: the task then weighs that region only.

    Inputs are ordered as ``heater_nodes`` (the default grid in C order: ``a = ay * m + ax``).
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
        heaters_per_side: int | None = None,
        heater_nodes: Sequence[Sequence[int]] | None = None,
        heater_sigma: float = 0.07,
        heater_peak: float = 2.0,
        sensor_nodes: Sequence[Sequence[int]] | None = None,
        regions: dict | None = None,
    ) -> None:
        set_heat_physics(self, n=n, length=length, dt=dt, T_initial=T_initial, T_right=T_right, K0=K0, K_x=K_x,
                         K_T=K_T, T_ref=T_ref, T_scale=T_scale, K_floor=K_floor, eta=eta,
                         heater_sigma=heater_sigma, heater_peak=heater_peak)

        n = self.n
        self.dx = self.length / n
        self.dy = self.length / (n - 1)
        self.x_grid = np.arange(n) * self.dx          # (n,) column positions
        self.y_grid = np.arange(n) * self.dy          # (n,) row positions
        self.grid_shape = (n, n)
        yy, xx = np.meshgrid(self.y_grid, self.x_grid, indexing="ij")
        self.coords = np.stack([xx.ravel(), yy.ravel()], axis=1)  # (n_x, 2): (x, y) of state j*n+i

        if heater_nodes is not None and heaters_per_side is not None:
            raise ModelError("model.params.heater_nodes: give either heater_nodes or heaters_per_side, not both")
        if heater_nodes is None:
            m = 3 if heaters_per_side is None else heaters_per_side
            if isinstance(m, bool) or not isinstance(m, (int, np.integer)) or not 1 <= m <= n:
                raise ModelError(f"model.params.heaters_per_side: must be an integer in 1..{n}, got {m!r}")
            heater_nodes = self._default_nodes(int(m))
        self.heater_nodes = self._nodes("heater_nodes", heater_nodes)
        self.sensor_nodes = self._nodes("sensor_nodes", self.heater_nodes if sensor_nodes is None else sensor_nodes)
        self._sensor_index = self.sensor_nodes[:, 1] * n + self.sensor_nodes[:, 0]

        self.n_x = n * n
        self.n_u = len(self.heater_nodes)
        self.n_y = len(self.sensor_nodes)
        cx = self.x_grid[self.heater_nodes[:, 0]]
        cy = self.y_grid[self.heater_nodes[:, 1]]
        # The Gaussians are separable: b_a(x, y) = peak gx_a(x) gy_a(y), (n_u, n) each, so that
        # the profiles cost 2 n, not n^2, numbers per heater. Heaters in one column (same ix)
        # share gx: their sum is one outer product per column (3, not 9, by default).
        self._gx = np.exp(-0.5 * ((self.x_grid[None, :] - cx[:, None]) / self.heater_sigma) ** 2)
        self._gy = self.heater_peak * np.exp(-0.5 * ((self.y_grid[None, :] - cy[:, None]) / self.heater_sigma) ** 2)
        self._columns = [np.flatnonzero(self.heater_nodes[:, 0] == ix) for ix in np.unique(self.heater_nodes[:, 0])]
        # The same columns flattened for the compiled step: heaters _column_order[s[c]:s[c + 1]]
        # share the profile along x _column_gx[c], (n_columns, n).
        self._column_order = np.concatenate(self._columns)
        self._column_starts = np.cumsum([0] + [len(col) for col in self._columns])
        self._column_gx = np.ascontiguousarray(self._gx[[col[0] for col in self._columns]])
        self._K_space = self.K0 * (1.0 + self.K_x * self.x_grid / self.length)  # (n,) along x
        self.input_names = [f"heater@({a:.3f},{b:.3f})m" for a, b in zip(cx, cy)]
        self.output_names = [f"T@({self.coords[i, 0]:.3f},{self.coords[i, 1]:.3f})m" for i in self._sensor_index]
        self.u_lower = np.zeros(self.n_u)
        self.u_upper = np.full(self.n_u, 20.0)
        if regions is not None:
            self.regions = self._regions(regions)

    def _regions(self, regions) -> dict[str, np.ndarray]:
        expected = "model.params.regions: expected a mapping of names to [x_lo, x_hi, y_lo, y_hi] in m"
        if not isinstance(regions, dict) or not regions:
            raise ModelError(f"{expected}, got {regions!r}")
        out = {}
        for name, box in regions.items():
            if (not isinstance(name, str) or isinstance(box, (str, bytes)) or not hasattr(box, "__len__")
                    or len(box) != 4 or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in box)):
                raise ModelError(f"{expected}, got {name!r}: {box!r}")
            x_lo, x_hi, y_lo, y_hi = (float(v) for v in box)
            tol = 1e-9 * self.length
            mask = ((self.coords[:, 0] >= x_lo - tol) & (self.coords[:, 0] <= x_hi + tol)
                    & (self.coords[:, 1] >= y_lo - tol) & (self.coords[:, 1] <= y_hi + tol))
            if not mask.any():
                raise ModelError(f"model.params.regions: {name!r} = {list(box)} holds no grid node")
            out[name] = mask.astype(float)
        return out

    def _default_nodes(self, m: int) -> list[tuple[int, int]]:
        """Nodes nearest ``(2a+1)/(2m) L`` (ties up; integer arithmetic, no float rounding), the
        ``y`` indices mirrored (``iy[m-1-a] = n-1 - iy[a]``) so that the layout is symmetric in
        ``y``; only a middle row (odd ``m``) with even ``n`` cannot be: it takes row ``n/2``."""
        n, a = self.n, np.arange(m)
        ix = np.minimum(((2 * a + 1) * n + m) // (2 * m), n - 1)
        iy = ((2 * a + 1) * (n - 1) + m) // (2 * m)
        upper = a > (m - 1) / 2
        iy[upper] = (n - 1) - iy[m - 1 - a[upper]]
        return [(int(i), int(j)) for j in iy for i in ix]

    def _nodes(self, name: str, nodes) -> np.ndarray:
        expected = f"model.params.{name}: expected a non-empty list of [ix, iy] grid index pairs"
        if isinstance(nodes, (str, bytes)) or not hasattr(nodes, "__iter__"):
            raise ModelError(f"{expected}, got {nodes!r}")
        pairs = list(nodes)
        if not pairs or any(isinstance(p, (str, bytes)) or not hasattr(p, "__len__") or len(p) != 2 for p in pairs):
            raise ModelError(f"{expected}, got {nodes!r}")
        if any(isinstance(v, bool) or not isinstance(v, (int, np.integer)) for p in pairs for v in p):
            raise ModelError(f"{expected}, got {nodes!r}")
        arr = np.array([[int(p[0]), int(p[1])] for p in pairs])
        if (arr < 0).any() or (arr >= self.n).any():
            raise ModelError(f"model.params.{name}: indices must be in 0..{self.n - 1}, got {arr.tolist()}")
        return arr

    # -- the black box -------------------------------------------------------------------

    def initial_state(self) -> np.ndarray:
        """``(n_x,)`` uniform initial temperature."""
        return np.full(self.n_x, self.T_initial)

    def diffusivity(self, T: np.ndarray) -> np.ndarray:
        """``K(x, y, T)``, ``(B, n_x)`` for ``T`` of shape ``(B, n_x)``."""
        factor = np.maximum(self.K_floor, 1.0 + self.K_T * (T - self.T_ref) / self.T_scale)
        return (factor.reshape(-1, self.n, self.n) * self._K_space).reshape(T.shape)

    def heater_profile(self, a: int) -> np.ndarray:
        """``(n_x,)`` heating rate [F/s] of heater ``a`` per unit input."""
        return (self._gy[a][:, None] * self._gx[a][None, :]).ravel()

    def step(self, x: np.ndarray, u: np.ndarray, k: int) -> np.ndarray:
        """One Douglas ADI step: ``(B, n_x), (B, n_u) -> (B, n_x)``, by the kernel in force."""
        check_step_args("heat2d", x, u, self.n_x, self.n_u)
        return self._STEPS[tridiag.kernel()](self, x, u, k)

    def _step_numba(self, x: np.ndarray, u: np.ndarray, k: int) -> np.ndarray:
        """The compiled step: :func:`_douglas_rollouts` over the rollouts, split by rows over
        threads for a large batch (:mod:`.threads`: the same bits)."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        u = np.ascontiguousarray(u, dtype=np.float64)
        B, n = x.shape[0], self.n
        lanes, width = self._numba_blocks()
        n_columns = len(self._columns)
        out = self._outputs.empty((B, n, n))   # written whole by the kernel (buffers.py)
        x3 = x.reshape(B, n, n)
        kernel = tridiag.compiled(_douglas_rollouts)

        def rows(lo: int, hi: int) -> None:   # rollouts lo..hi-1, on a workspace of their own
            kernel(
                x3[lo:hi], u[lo:hi], self._K_space, self._column_gx, self._gy, self._column_order,
                self._column_starts, self.dt / self.dx**2, self.dx**2 / self.dy**2, 1.0 + self.eta * self.dt,
                self.K_floor, self.K_T, self.T_ref, self.T_scale, self.dt, self.T_right, out[lo:hi],
                *(self._workspace(shape) for shape in ((n_columns, n), (n_columns, lanes), (n, lanes + 2),
                                                       (4, n, lanes), (2, n, width))),
            )

        threads.over_ranges(rows, B, self.n_x)
        return out.reshape(B, self.n_x)

    def _numba_blocks(self) -> tuple[int, int]:
        """Rows per block of the compiled x sweep (lanes) and columns per strip of its y sweep.

        Any values give the same bits; these are for speed. Lanes: :func:`.tridiag.lanes_for`'s
        bound for a workspace of 5 lane-major rows per node (20 lanes at n = 100, 24 at 1000),
        spread evenly over the blocks and rounded up to whole vectors (the padding rows are
        wasted work). Strips: 256 columns bound the y workspace at ``2 * 256 n`` numbers; the
        width hardly matters (n = 1000: 32 .. 1000 columns within 10 %).
        """
        n = self.n
        blocks = -(-n // tridiag.lanes_for(n, 5))
        lanes = -(-n // blocks)
        return lanes + (-lanes % 4), min(n, 256)

    def _step_lapack(self, x: np.ndarray, u: np.ndarray, k: int) -> np.ndarray:
        """The numpy reference step (its tridiagonal solves by :func:`_solve_rows`).

        Large batches are cut into blocks of rollouts of about ``2^16`` unknowns (heat1d's
        cache blocking); a rollout larger than that is one block.
        """
        # float64 as the compiled step (solve_rows writes its solutions into float64 arrays)
        x = np.asarray(x, dtype=np.float64)
        u = np.asarray(u, dtype=np.float64)
        return in_row_blocks(self._step_block, x, u, k, max(1, self._BLOCK_UNKNOWNS // self.n_x))

    _BLOCK_UNKNOWNS = 1 << 16

    def _step_block(self, x: np.ndarray, u: np.ndarray, k: int) -> np.ndarray:
        B, n, dt = x.shape[0], self.n, self.dt
        T = x.reshape(B, n, n)                                   # [b, j (y), i (x)]
        rx = (dt / self.dx**2) * self.diffusivity(x).reshape(B, n, n)
        ry = rx * (self.dx**2 / self.dy**2)
        # dt A_y T^n, mirrored ghost rows at y = 0 and y = L.
        Ay = np.empty_like(T)
        Ay[:, 1:-1] = (T[:, :-2] + T[:, 2:]) - 2.0 * T[:, 1:-1]
        Ay[:, 0] = 2.0 * (T[:, 1] - T[:, 0])
        Ay[:, -1] = 2.0 * (T[:, -2] - T[:, -1])
        Ay *= ry

        rhs = T + Ay
        # Sum over the few heaters elementwise (not a BLAS matmul, whose kernels depend on the
        # batch size): each rollout's bits are independent of the batch it is stepped in.
        for col in self._columns:
            profile_y = (dt * u[:, col[0], None]) * self._gy[col[0]]          # (B, n) along y
            for a in col[1:]:
                profile_y += (dt * u[:, a, None]) * self._gy[a]
            rhs += profile_y[:, :, None] * self._gx[col[0]]
        rhs[:, :, -1] += rx[:, :, -1] * self.T_right
        # x sweep: rows (b, j), ghost column T[:, :, -1] = T[:, :, 1] at x = 0.
        upper = -rx
        upper[:, :, 0] *= 2.0
        diag = (1.0 + self.eta * dt) + 2.0 * rx
        lower = np.negative(rx, out=rx)
        Ts = _solve_rows(lower.reshape(B * n, n), diag.reshape(B * n, n), upper.reshape(B * n, n),
                         rhs.reshape(B * n, n)).reshape(B, n, n)
        del lower, diag, upper, rhs, rx
        # y sweep on the transposed layout: rows (b, i), ghost rows mirrored at both edges.
        rhs = np.ascontiguousarray((Ts - Ay).transpose(0, 2, 1))
        del Ts, Ay
        ryt = np.ascontiguousarray(ry.transpose(0, 2, 1))
        del ry
        upper = -ryt
        upper[:, :, 0] *= 2.0
        lower = -ryt
        lower[:, :, -1] *= 2.0
        diag = np.multiply(ryt, 2.0, out=ryt)
        diag += 1.0
        sol = _solve_rows(lower.reshape(B * n, n), diag.reshape(B * n, n), upper.reshape(B * n, n),
                          rhs.reshape(B * n, n))
        return np.ascontiguousarray(sol.reshape(B, n, n).transpose(0, 2, 1)).reshape(B, self.n_x)

    _STEPS = {"numba": _step_numba, "lapack": _step_lapack}  # keyed by tridiag.KERNELS

    def observe(self, x: np.ndarray) -> np.ndarray:
        """Sensor temperatures, ``(B, n_x) -> (B, n_y)``."""
        return x[:, self._sensor_index]

    def default_cost(self) -> dict:
        """150 F everywhere by ``hold_start``, held until the end, heaters in [0, 20]."""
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


def _douglas_rollouts(x, u, K_space, gx, gy, order, starts, c_r, c_y, c_diag, K_floor, K_T, T_ref, T_scale,
                      dt, T_right, out, P, Pb, Tb, xw, yw):  # pragma: no cover - compiled by numba
    """The numba kernel of :meth:`Heat2D.step`: ``x (B, n, n), u (B, n_u) -> out (B, n, n)``.

    One rollout at a time, the two sweeps of :meth:`Heat2D._step_block` with their operations in
    the same order, each tridiagonal system built as it is eliminated (Thomas: ``dgtsv`` without
    pivoting, :mod:`.tridiag`). The x sweep takes a block of ``lanes`` rows at a time, one row
    per lane of a lane-major workspace (``[i, g]``: row ``j0 + g``, column ``i``), so that the
    eliminations of independent rows overlap instead of each waiting for its own divisions; the
    last block is padded with copies of valid rows, whose results are dropped. It writes
    ``T* - dt A_y T^n`` to ``out``. The y sweep then runs down strips of ``width`` columns, in
    place in ``out``, with the column index innermost (contiguous: no transpose). A node's
    arithmetic is the same scalar IEEE sequence whatever its lane, block or strip, so a
    rollout's bits depend on it alone.

    Workspace: ``P (n_columns, n)`` the heater sums along ``y`` of each column of heaters, and
    ``Pb (n_columns, lanes)`` their values on the block's rows; ``Tb (n, lanes + 2)`` the block's
    rows of ``T^n`` with a neighbour row on either side (mirrored at the insulated edges);
    ``xw (4, n, lanes)``: ``r = dt/dx^2 K``, the right-hand side (then ``b'``, then ``T*``),
    ``d'`` (then ``T* - dt A_y T^n``) and ``dt A_y T^n``; ``yw (2, n, width)``: ``r dx^2/dy^2``
    and ``d'`` of the y sweep.
    """
    B, n = x.shape[0], x.shape[1]
    n_columns = starts.shape[0] - 1
    lanes = Tb.shape[1] - 2
    width = yw.shape[2]
    r, w, d, A = xw[0], xw[1], xw[2], xw[3]
    ry, dy = yw[0], yw[1]
    for b in range(B):
        # Heater sums along y per column of heaters, in the reference's order.
        for c in range(n_columns):
            a = order[starts[c]]
            s = dt * u[b, a]
            for j in range(n):
                P[c, j] = s * gy[a, j]
            for q in range(starts[c] + 1, starts[c + 1]):
                a = order[q]
                s = dt * u[b, a]
                for j in range(n):
                    P[c, j] += s * gy[a, j]
        # x sweep: (I - dt A_x) T* = T^n + dt (A_y T^n + g), rows j0 .. j0 + lanes - 1.
        for j0 in range(0, n, lanes):
            for g in range(lanes + 2):
                jj = j0 - 1 + g
                if jj < 0:
                    jj = 1                  # ghost row T[-1] = T[1] (y = 0)
                elif jj == n:
                    jj = n - 2              # ghost row T[n] = T[n-2] (y = L)
                elif jj > n:
                    jj = n - 1              # padding
                row = x[b, jj]
                for i in range(n):
                    Tb[i, g] = row[i]
            for c in range(n_columns):
                for g in range(lanes):
                    Pb[c, g] = P[c, min(j0 + g, n - 1)]
            # With the mirrored ghost rows, (T[j-1] + T[j+1]) - 2 T[j] is the reference's edge
            # formula 2 (T[1] - T[0]) bitwise (doubling is exact).
            for i in range(n):
                K_i = K_space[i]
                for g in range(lanes):
                    T = Tb[i, g + 1]
                    factor = 1.0 + K_T * (T - T_ref) / T_scale
                    rr = c_r * (K_i * (K_floor if factor < K_floor else factor))  # nan stays nan
                    Ay = ((Tb[i, g] + Tb[i, g + 2]) - 2.0 * T) * (rr * c_y)
                    r[i, g] = rr
                    A[i, g] = Ay
                    w[i, g] = T + Ay
                for c in range(n_columns):
                    h = gx[c, i]
                    for g in range(lanes):
                        w[i, g] += Pb[c, g] * h
            for g in range(lanes):
                w[n - 1, g] += r[n - 1, g] * T_right
                d[0, g] = c_diag + 2.0 * r[0, g]
            for i in range(1, n):
                ghost = 2.0 if i == 1 else 1.0  # upper_0 = -2 r_0 (ghost column T[:, -1] = T[:, 1])
                for g in range(lanes):
                    rr = r[i, g]
                    fact = -rr / d[i - 1, g]
                    d[i, g] = (c_diag + 2.0 * rr) - fact * -(ghost * r[i - 1, g])
                    w[i, g] = w[i, g] - fact * w[i - 1, g]
            # Back substitution; d' is spent as it goes and takes T* - dt A_y T^n.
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
                row = out[b, j0 + g]
                for i in range(n):
                    row[i] = d[i, g]
        # y sweep: (I - dt A_y) T^{n+1} = T* - dt A_y T^n, columns i0 .. i0 + q - 1, in place.
        # Row slices as views: indices from 0 let LLVM drop numba's negative-index wraparound.
        for i0 in range(0, n, width):
            q = min(width, n - i0)
            K = K_space[i0:i0 + q]
            for j in range(n):
                row = x[b, j, i0:i0 + q]
                for t in range(q):
                    factor = 1.0 + K_T * (row[t] - T_ref) / T_scale
                    ry[j, t] = (c_r * (K[t] * (K_floor if factor < K_floor else factor))) * c_y
            for t in range(q):
                dy[0, t] = 2.0 * ry[0, t] + 1.0
            for j in range(1, n):
                lo = 2.0 if j == n - 1 else 1.0   # lower_{n-1} = -2 r_y (ghost row at y = L)
                up = 2.0 if j == 1 else 1.0       # upper_0 = -2 r_y (ghost row at y = 0)
                row, prev = out[b, j, i0:i0 + q], out[b, j - 1, i0:i0 + q]
                for t in range(q):
                    rr = ry[j, t]
                    fact = -(lo * rr) / dy[j - 1, t]
                    dy[j, t] = (2.0 * rr + 1.0) - fact * -(up * ry[j - 1, t])
                    row[t] = row[t] - fact * prev[t]
            row = out[b, n - 1, i0:i0 + q]
            for t in range(q):
                row[t] = row[t] / dy[n - 1, t]
            for j in range(n - 2, -1, -1):
                up = 2.0 if j == 0 else 1.0
                row, below = out[b, j, i0:i0 + q], out[b, j + 1, i0:i0 + q]
                for t in range(q):
                    row[t] = (row[t] - -(up * ry[j, t]) * below[t]) / dy[j, t]
    return out
