"""Plugin models for the tests, loaded through ``model.factory: "tests.plugins.linear:..."``.

A stable linear chain with known matrices: the tests compare what the tool learns from the
black box (Markov parameters, ROM, gains) with what these matrices say.
"""

import numpy as np


class LinearChain:
    """x_{k+1} = A x_k + B u_k, y_k = C x_k (+ an offset so the nominal is not zero)."""

    def __init__(self, n: int = 8, n_u: int = 2, n_y: int = 2, decay: float = 0.9, dt: float = 0.1, seed: int = 0):
        rng = np.random.default_rng(seed)
        self.n_x, self.n_u, self.n_y, self.dt = n, n_u, n_y, dt
        self.A = decay * np.eye(n) + 0.05 * np.diag(np.ones(n - 1), -1)
        self.B = rng.standard_normal((n, n_u)) * 0.3
        self.C = rng.standard_normal((n_y, n)) * 0.5
        self.x0 = np.linspace(1.0, 2.0, n)

    def initial_state(self):
        return self.x0.copy()

    def step(self, x, u, k):
        return x @ self.A.T + u @ self.B.T

    def observe(self, x):
        return x @ self.C.T


def make_model(**params):
    return LinearChain(**params)


class _WrongShape(LinearChain):
    def step(self, x, u, k):
        return (x @ self.A.T)[:, :-1]


class _Diverges(LinearChain):
    def step(self, x, u, k):
        out = x @ self.A.T + u @ self.B.T
        if k >= 3:
            out[:, 0] = np.nan
        return out


class _Raises(LinearChain):
    def step(self, x, u, k):
        raise RuntimeError("solver blew up")


def wrong_shape(**params):
    return _WrongShape(**params)


def diverges(**params):
    return _Diverges(**params)


def raises(**params):
    return _Raises(**params)


def not_a_model(**params):
    return {"n_x": 3}
