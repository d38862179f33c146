"""An example plugin model: a 1-D advection-diffusion channel (batch-first, noise-free).

``dc/dt = D d2c/dx2 - v dc/dx - k c + sum_i b_i(x) u_i`` on ``[0, 1]`` with ``c = 0`` at both
ends; implicit (backward Euler) in time with upwind advection, so one banded matrix serves every
rollout: the whole batch is solved at once as right-hand sides of ``solve_banded``.

Use it with::

    model:
      factory: "examples.advection_diffusion:make_model"
      params: {n: 200}

(`soc` imports factories from the working directory too, so run it from the repository root.)
"""

import numpy as np
from scipy.linalg import solve_banded


class AdvectionDiffusion:
    def __init__(self, n=200, D=2e-3, v=0.05, decay=0.01, dt=0.1, actuators=(0.2, 0.5), sensors=(0.35, 0.65, 0.9)):
        self.n_x, self.n_u, self.n_y, self.dt = int(n), len(actuators), len(sensors), float(dt)
        dx = 1.0 / (n + 1)
        self.coords = dx * np.arange(1, n + 1)
        diff, adv = D * dt / dx**2, v * dt / dx
        ab = np.zeros((3, n))
        ab[0, 1:] = -diff                       # super-diagonal
        ab[1, :] = 1 + 2 * diff + adv + decay * dt
        ab[2, :-1] = -diff - adv                # sub-diagonal (upwind: flow to the right)
        self._ab = ab
        self._B = np.exp(-0.5 * ((self.coords[:, None] - np.asarray(actuators)[None]) / 0.03) ** 2)
        self._sensors = np.searchsorted(self.coords, sensors)
        self.u_lower = np.zeros(self.n_u)       # sources only add material
        self.u_upper = np.full(self.n_u, 5.0)

    def initial_state(self):
        return np.zeros(self.n_x)

    def step(self, x, u, k):
        rhs = x + self.dt * (u @ self._B.T)
        return solve_banded((1, 1), self._ab, rhs.T).T

    def observe(self, x):
        return x[:, self._sensors]


def make_model(**params):
    return AdvectionDiffusion(**params)
