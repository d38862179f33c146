"""Plugin models for the report, warning and divergence tests (``tests.plugins.report_models:...``).

- :func:`small_field`: a field of ~0.1 driven by commands of ~1 (the scale that made a first run
  meaningless with the generic control weight); with a band, so a miss can be judged.
- :func:`scattered`: a 2-D model on scattered nodes (``coords (n_x, 2)``, no ``grid_shape``).
- :func:`overflows`: an unstable chain whose state is multiplied by 1e100 once it leaves
  ``|x| <= 10`` (finite at first, then beyond float range): the open loop drifts there under the
  process noise, the feedback does not.
"""

import numpy as np


class SmallField:
    """``x_{k+1} = a x_k + b (S u_k)``: n_x states near 0.1, n_u inputs, each spread over the
    states by a smooth kernel S (rows sum to 1), steady-state gain ``b / (1 - a) = 0.1`` per unit
    command, so holding the initial field (0.1) takes commands of ~1. Sensors at the inputs."""

    def __init__(self, n: int = 12, n_u: int = 3, a: float = 0.9, gain: float = 0.1, dt: float = 0.1,
                 band: float | None = 0.003, hold_start: float = 2.0):
        self.n_x, self.n_u, self.n_y, self.dt = n, n_u, n_u, dt
        self.a, self.b = a, gain * (1 - a)
        pos = np.linspace(0.0, 1.0, n)
        centres = np.linspace(0.1, 0.9, n_u)
        S = np.exp(-0.5 * ((pos[:, None] - centres[None]) / 0.25) ** 2)
        self.S = S / S.sum(axis=1, keepdims=True)
        self.sensors = np.searchsorted(pos, centres)
        self.x0 = np.full(n, 0.1)
        self.coords = pos
        self._band, self._hold = band, hold_start

    def initial_state(self):
        return self.x0.copy()

    def step(self, x, u, k):
        return self.a * x + self.b * (u @ self.S.T)

    def observe(self, x):
        return np.ascontiguousarray(x[:, self.sensors])

    def default_cost(self):
        return {"target": "initial", "hold_start": self._hold, "transient_weight": 1.0, "hold_weight": 1.0,
                "band": self._band}


def small_field(**params):
    return SmallField(**params)


class Scattered(SmallField):
    """SmallField on ``n`` scattered nodes of the unit square (coords ``(n, 2)``, no grid)."""

    def __init__(self, n: int = 40, n_u: int = 3, seed: int = 0, **kw):
        super().__init__(n=n, n_u=n_u, **kw)
        rng = np.random.default_rng(seed)
        self.coords = rng.random((n, 2))
        centres = np.array([[0.2, 0.3], [0.8, 0.4], [0.5, 0.8]])[:n_u]
        d2 = ((self.coords[:, None] - centres[None]) ** 2).sum(axis=2)
        S = np.exp(-0.5 * d2 / 0.3**2)
        self.S = S / S.sum(axis=1, keepdims=True)
        self.sensors = np.argmin(d2, axis=0)
        # a field that is not uniform: a gradient across the square
        self.x0 = 0.1 + 0.02 * self.coords[:, 0]

    coords_unit = "m"


def scattered(**params):
    return Scattered(**params)


class Overflows:
    """A scalar chain ``x_{k+1} = 1.2 x_k + u_k``, ``y = x``, from x_0 = 1: the nominal holds it
    at 1; past ``|x| > 10`` the step multiplies by 1e100 (finite states whose cost overflows), or
    with ``nan=True`` returns NaN there."""

    n_x = n_u = n_y = 1
    dt = 0.1

    def __init__(self, nan: bool = False):
        self.nan = nan

    def initial_state(self):
        return np.ones(1)

    def step(self, x, u, k):
        out = 1.2 * x + u
        with np.errstate(over="ignore"):
            return np.where(np.abs(x) > 10.0, np.nan if self.nan else out * 1e100, out)

    def observe(self, x):
        return x.copy()


def overflows(**params):
    return Overflows(**params)
