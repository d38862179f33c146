"""A linear chain with disturbance channels, an initial spread and default noise, for the
noise tests: ``x_{k+1} = A x_k + B u_k + G w_k``, ``y_k = C x_k``, ``Sigma_0 = F F'``."""

import numpy as np

from tests.plugins.linear import LinearChain


class DisturbedChain(LinearChain):
    """:class:`LinearChain` with ``n_w`` disturbance channels ``G`` (not the inputs' ``B``), an
    optional ``initial_spread()`` of rank ``r0`` and an optional ``default_noise()``."""

    def __init__(self, n: int = 8, n_u: int = 2, n_y: int = 2, n_w: int = 3, r0: int = 0,
                 noise: dict | None = None, **kw):
        super().__init__(n=n, n_u=n_u, n_y=n_y, **kw)
        rng = np.random.default_rng(7)
        self.n_w = n_w
        self.G = rng.standard_normal((n, n_w)) * 0.4
        self.F = rng.standard_normal((n, r0)) * 0.5 if r0 else None
        self._noise = noise
        self.calls_with_w = 0

    def step(self, x, u, k, w=None):
        out = x @ self.A.T + u @ self.B.T
        if w is not None:
            self.calls_with_w += 1
            out = out + w @ self.G.T
        return out

    def initial_spread(self):
        if self.F is None:
            raise AttributeError("no initial spread")
        return self.F.copy()

    def default_noise(self):
        return dict(self._noise) if self._noise is not None else {}


def make(**params):
    return DisturbedChain(**params)
