"""A controlgym-like linear benchmark system as a plugin (no controlgym needed), for the tests
of the oracle and the ROM-LQG against the exact LQG:

    x_{k+1} = A x_k + B u_k + B1 w_k,   y_k = C x_k (+ the sensor noise the noise section draws),
    z_k = C1 x_k + D12 u_k,   x_0 ~ N(0, spread^2 I),

with the task and the noise of the benchmark as the model's defaults (``cost: {}``: the H2 cost
``sum_k ||z_k||^2``; ``noise: {}``: ``w ~ N(0, noise_cov I)`` on the ``n_w`` channels, an
independent sensor noise ``sensor_cov I``, ``initial_cov: model``). ``degenerate=True``: D12
square and invertible with an unstable A, so the inputs can cancel z while a mode grows.
"""

import numpy as np


class BenchmarkSystem:
    def __init__(self, n: int = 5, n_u: int = 2, n_y: int = 2, n_w: int = 3, rho: float = 1.04,
                 degenerate: bool = False, noise_cov: float = 0.1, sensor_cov: float = 0.02,
                 spread: float = 0.3, seed: int = 0):
        rng = np.random.default_rng(seed)
        A = rng.standard_normal((n, n))
        self.A = A * (rho / np.abs(np.linalg.eigvals(A)).max())
        self.B = rng.standard_normal((n, n_u)) * 0.5
        self.B1 = rng.standard_normal((n, n_w)) * 0.5
        self.C = rng.standard_normal((n_y, n)) * 0.7
        n_z = n_u if degenerate else n_u + 2
        self.C1 = rng.standard_normal((n_z, n)) * 0.5
        self.D12 = np.eye(n_u) if degenerate else rng.standard_normal((n_z, n_u)) * 0.4
        self.n_x, self.n_u, self.n_y, self.n_w, self.n_z = n, n_u, n_y, n_w, n_z
        self.dt = 0.1
        self.noise_cov, self.sensor_cov, self.spread = noise_cov, sensor_cov, spread

    def initial_state(self):
        return np.zeros(self.n_x)

    def step(self, x, u, k, w=None):
        out = x @ self.A.T + u @ self.B.T
        return out if w is None else out + w @ self.B1.T

    def observe(self, x):
        return x @ self.C.T

    def performance(self, x, u):
        return x @ self.C1.T + u @ self.D12.T

    def initial_spread(self):
        return self.spread * np.eye(self.n_x)

    def default_cost(self):
        return {"target": 0.0, "state_weight": 0.0, "performance_weight": 1.0, "performance_target": 0.0,
                "control_weight": 0.0, "hold_start": 0.0, "transient_weight": 1.0, "hold_weight": 1.0,
                "covariance_weight": 0.0}

    def default_noise(self):
        return {"process_cov": self.noise_cov, "measurement_cov": self.sensor_cov, "initial_cov": "model"}


def make(**params):
    return BenchmarkSystem(**params)
