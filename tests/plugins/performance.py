"""A linear chain with performance outputs z = C1 x + D12 u and a region, for the task tests."""

import numpy as np

from tests.plugins.linear import LinearChain


class PerformanceChain(LinearChain):
    """:class:`LinearChain` plus ``performance(x, u) = x C1' + u D12'`` (known C1, D12) and
    ``regions = {"front": states 0..n/2-1, "tail": weights on the last states}``."""

    def __init__(self, n: int = 8, n_u: int = 2, n_y: int = 2, n_z: int = 3, seed: int = 0):
        super().__init__(n=n, n_u=n_u, n_y=n_y, seed=seed)
        rng = np.random.default_rng(seed + 1)
        self.C1 = rng.standard_normal((n_z, n)) * 0.4
        self.D12 = rng.standard_normal((n_z, n_u)) * 0.3
        front = np.zeros(n)
        front[: n // 2] = 1.0
        tail = np.zeros(n)
        tail[-2:] = [1.0, 3.0]
        self.regions = {"front": front, "tail": tail}

    def performance(self, x, u):
        return x @ self.C1.T + u @ self.D12.T


def make(**params):
    return PerformanceChain(**params)
