"""The smallest heat1d experiment the whole pipeline runs on in about a second (shared by tests)."""

import copy

_TINY = {
    "model": {"name": "heat1d", "params": {"n": 10}},
    "horizon": {"steps": 16},
    "noise": {"process_cov": 1.0, "measurement_cov": 1.0, "initial_cov": 1.0},
    "cost": {"hold_start": 2.0},
    "optimize": {"method": "lbfgsb", "max_iter": 3, "ensemble_size": 6, "seed": 0},
    "identify": {"impulse": 0.01, "p": 3, "q": 3},
    "evaluate": {"runs": 50, "seed": 1, "controllers": ["closed_loop", "open_loop", "oracle"],
                 "figures": False},
}


def tiny_config(**sections) -> dict:
    """A fresh copy of the tiny config; ``evaluate={"runs": 120}`` updates that section."""
    data = copy.deepcopy(_TINY)
    for name, values in sections.items():
        data.setdefault(name, {}).update(values)
    return data
