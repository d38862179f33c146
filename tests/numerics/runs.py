"""The Monte Carlo's arguments from loose arrays, for tests that build their own nominal and noise."""

import numpy as np

from soc_cli.numerics.linear import Nominal, NoiseModel
from soc_cli.numerics.simulation.montecarlo import RunPlan, simulate


def noise_model(initial_std, W_sqrt, V_sqrt) -> NoiseModel:
    """The noise whose square roots are ``W_sqrt``, ``V_sqrt`` and whose initial spread is ``initial_std``."""
    W_sqrt, V_sqrt, std = (np.asarray(a, float) for a in (W_sqrt, V_sqrt, initial_std))
    return NoiseModel(W=W_sqrt @ W_sqrt.T, V=V_sqrt @ V_sqrt.T, initial_var=std**2, W_sqrt=W_sqrt, V_sqrt=V_sqrt)


def simulate_arrays(model, controller, x, u, y, cost, runs, seed, initial_std, W_sqrt, V_sqrt, batch,
                    bounds=None, **kw):
    """:func:`simulate` on the nominal ``(x, u, y)`` and the noise of ``noise_model``."""
    return simulate(model, controller, Nominal(u=u, y=y, x=x), cost, noise_model(initial_std, W_sqrt, V_sqrt),
                    RunPlan(runs, seed, batch, bounds), **kw)
