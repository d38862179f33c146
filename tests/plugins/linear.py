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

    def nominal(self, u):
        """The noise-free states ``(N+1, n_x)`` from ``x0`` under ``u (N, n_u)``, one step call each."""
        x = np.empty((u.shape[0] + 1, self.n_x))
        x[0] = self.x0
        for k in range(u.shape[0]):
            x[k + 1] = self.step(x[k:k + 1], u[k:k + 1], k)[0]
        return x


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


# --- misbehaving models for tests/test_bad_inputs.py ----------------------------------------


class _WrongObserve(LinearChain):
    def observe(self, x):
        return x @ self.C.T[:, :1]


class _NonFiniteAtK(LinearChain):
    """Fine until k = 5, then +inf in one state."""

    def step(self, x, u, k):
        out = x @ self.A.T + u @ self.B.T
        if k == 5:
            out[:, -1] = np.inf
        return out


class _RaisesAtK(LinearChain):
    def step(self, x, u, k):
        if k == 4:
            raise ValueError("negative density in cell 3")
        return x @ self.A.T + u @ self.B.T


class _WrongInitialState(LinearChain):
    def initial_state(self):
        return np.ones(self.n_x + 1)


class _ObjectDtype(LinearChain):
    def step(self, x, u, k):
        return (x @ self.A.T + u @ self.B.T).astype(object)


class _ComplexDtype(LinearChain):
    def step(self, x, u, k):
        return (x @ self.A.T + u @ self.B.T) + 0j


class _ReturnsList(LinearChain):
    def step(self, x, u, k):
        return (x @ self.A.T + u @ self.B.T).tolist()


class _ObserveNaN(LinearChain):
    def observe(self, x):
        y = x @ self.C.T
        y[:, 0] = np.nan
        return y


class _NoStates:
    n_x, n_u, n_y, dt = 0, 1, 1, 0.1

    def initial_state(self):
        return np.zeros(0)

    def step(self, x, u, k):
        return x

    def observe(self, x):
        return np.zeros((x.shape[0], 1))


class _BadDt(LinearChain):
    def __init__(self, **params):
        super().__init__(**params)
        self.dt = -0.1


class _NoObserve:
    n_x, n_u, n_y, dt = 2, 1, 1, 0.1

    def initial_state(self):
        return np.zeros(2)

    def step(self, x, u, k):
        return x


def wrong_observe(**params):
    return _WrongObserve(**params)


def nonfinite_at_k5(**params):
    return _NonFiniteAtK(**params)


def raises_at_k4(**params):
    return _RaisesAtK(**params)


def wrong_initial_state(**params):
    return _WrongInitialState(**params)


def object_dtype(**params):
    return _ObjectDtype(**params)


def complex_dtype(**params):
    return _ComplexDtype(**params)


def returns_list(**params):
    return _ReturnsList(**params)


def observe_nan(**params):
    return _ObserveNaN(**params)


def no_states(**params):
    return _NoStates()


def bad_dt(**params):
    return _BadDt(**params)


def no_observe(**params):
    return _NoObserve()


def constructor_fails(**params):
    raise RuntimeError("licence server unreachable")


not_callable = 42


class _SpreadChain(LinearChain):
    """A linear chain with an initial spread ``Sigma_0 = F F'`` of ``spread`` smooth profiles
    (``initial_spread()``, for ``noise.initial_cov: model``)."""

    def __init__(self, spread: int = 2, spread_std: float = 0.5, **params):
        super().__init__(**params)
        s = np.linspace(0.0, 1.0, self.n_x)
        self.F = spread_std * np.stack([np.cos(np.pi * i * s) for i in range(spread)], axis=1)

    def initial_spread(self):
        return self.F.copy()


def spread_chain(**params):
    return _SpreadChain(**params)
