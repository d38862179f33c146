"""Validation of the physical parameters heat1d and heat2d share (one place for both)."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import ModelError

__all__ = ["number", "positive", "set_heat_physics"]


def number(name: str, value: Any) -> float:
    """``value`` as a finite float, else a ModelError naming ``model.params.<name>``."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ModelError(f"model.params.{name}: expected a number, got {value!r}")
    if not np.isfinite(value):
        raise ModelError(f"model.params.{name}: must be finite, got {value!r}")
    return float(value)


def positive(name: str, value: Any, allow_zero: bool = False) -> float:
    """A finite number ``> 0`` (``>= 0`` with ``allow_zero``)."""
    value = number(name, value)
    if value < 0 or (value == 0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise ModelError(f"model.params.{name}: must be a finite number {bound}, got {value!r}")
    return value


def set_heat_physics(model: Any, *, n: Any, length: Any, dt: Any, T_initial: Any, T_right: Any, K0: Any,
                     K_x: Any, K_T: Any, T_ref: Any, T_scale: Any, K_floor: Any, eta: Any, heater_sigma: Any,
                     heater_peak: Any) -> None:
    """Validate the heat models' shared parameters and set them as attributes of ``model``.

    ``K = K0 (1 + K_x x/L) max(K_floor, 1 + K_T (T - T_ref)/T_scale)`` must stay >= 0.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 3:
        raise ModelError(f"model.params.n: must be an integer >= 3, got {n!r}")
    model.n = int(n)
    model.length = positive("length", length)
    model.dt = positive("dt", dt)
    model.T_initial = number("T_initial", T_initial)
    model.T_right = number("T_right", T_right)
    model.K0 = positive("K0", K0, allow_zero=True)
    model.K_x = number("K_x", K_x)
    model.K_T = number("K_T", K_T)
    model.T_ref = number("T_ref", T_ref)
    model.T_scale = positive("T_scale", T_scale)
    model.K_floor = positive("K_floor", K_floor, allow_zero=True)
    model.eta = positive("eta", eta, allow_zero=True)
    model.heater_sigma = positive("heater_sigma", heater_sigma)
    model.heater_peak = number("heater_peak", heater_peak)
    if 1 + model.K_x < 0:
        raise ModelError(f"model.params.K_x: diffusivity would be negative at x = L (K_x = {model.K_x})")
