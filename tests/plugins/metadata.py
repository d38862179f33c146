"""A tiny linear plugin whose optional metadata comes from its params (tests/test_models.py).

``tagged(n=4, coords=..., grid_shape=..., state_unit=...)`` sets each given keyword as an
attribute of the model, so one factory serves every case of the metadata validation.
"""

import numpy as np


class Tagged:
    def __init__(self, n: int, **attributes):
        self.n_x, self.n_u, self.n_y, self.dt = n, 2, 1, 0.5
        for name, value in attributes.items():
            setattr(self, name, value)

    def initial_state(self):
        return np.zeros(self.n_x)

    def step(self, x, u, k):
        return 0.5 * x + u.sum(axis=1, keepdims=True)

    def observe(self, x):
        return x[:, :1]


def tagged(n: int = 4, **attributes):
    return Tagged(n, **attributes)
