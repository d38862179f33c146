"""How the LQR's state weights are made: the one place that knows it.

The task weighs the state by ``w_k mean_i (x_k,i - target_i)^2`` (:class:`~soc_cli.numerics.cost.TaskCost`),
that is ``dx' (w_k / n_x) I dx`` about the nominal. Every LQ problem of the package takes its
state weight from here:

* the design on the ROM (:func:`rom_state_weights`): the sensors' weight ``C_k' Q_y C_k``, on the
  task's schedule or not, plus, with performance outputs ``z = U' dx``, the task's own weight
  carried to the ROM through them, ``(w_k / n_x) C_z,k' C_z,k``;
* the full-order oracle: ``(w_k / n_x) I`` on the whole state (:func:`task_state_weight`);
* the MPC's stage weights: the design's, as gains.h5 stores them, or recovered from the Riccati
  recursion for a gains.h5 without them (:func:`design_state_weights`);
* the replanning's Gauss-Newton on the field: ``w_k / n_x`` (:func:`task_state_weight`).
"""

from __future__ import annotations

import numpy as np

from ..linear import ROM, Gains

__all__ = ["task_state_weight", "rom_state_weights", "design_state_weights", "SCHEDULES"]

SCHEDULES = ("constant", "task")


def task_state_weight(w: np.ndarray, n_x: int) -> np.ndarray:
    """``q_k = w_k / n_x`` (N+1,): the task's state term ``w_k mean_i dx_i^2`` is ``q_k ||dx||^2``."""
    return w / n_x


def rom_state_weights(C: np.ndarray, Q_y: np.ndarray, Q_f: np.ndarray, w: np.ndarray, schedule: str,
                      C_z: np.ndarray | None = None, n_x: int | None = None) -> np.ndarray:
    """The ROM's LQR state weights ``Q[k]`` (k < N) and ``Q[N] = Q_N``, shape (N+1, r, r).

    Sensors: ``Q_k = s_k C_k' Q_y C_k``, ``Q_N = s_N C_N' Q_f C_N`` with ``s_k = 1``
    (``schedule = "constant"``, ``docs/design.md`` "Conventions of the linear stages") or
    ``s_k = w_k / max w`` (``"task"``), ``w`` (N+1,) the task's state weight. Performance outputs
    ``z = U' dx`` (``C_z`` (N+1, r_z, r), U orthonormal) add the task's own weight on the field,
    ``w_k mean_i dx_i^2 ~ (w_k / n_x) ||z_k||^2``: ``+ (w_k / n_x) C_z,k' C_z,k`` at every k.
    """
    if schedule not in SCHEDULES:
        raise ValueError(f"rom_state_weights: schedule must be one of {SCHEDULES}, found {schedule!r}")
    Ct = np.swapaxes(C, 1, 2)
    Q = np.empty((C.shape[0], C.shape[2], C.shape[2]))
    Q[:-1] = Ct[:-1] @ Q_y @ C[:-1]
    Q[-1] = Ct[-1] @ Q_f @ C[-1]
    if schedule == "task":
        Q *= (w / np.max(w))[:, None, None]
    if C_z is not None:
        Q += task_state_weight(w, n_x)[:, None, None] * (np.swapaxes(C_z, 1, 2) @ C_z)
    return Q


def design_state_weights(rom: ROM, gains: Gains) -> np.ndarray:
    """The state weights ``Q (N+1, r, r)`` the gains were designed with: theirs (gains.h5's ``Q``),
    or, for gains without them, recovered from the Riccati recursion
    ``Q_k = S_k - A_k' S_{k+1} (A_k - B_k L_k)``, ``Q_N = S_N``."""
    if gains.Q is not None:
        return gains.Q
    gains.require("design_state_weights", "S")
    A, B, S, L = rom.A, rom.B, gains.S, gains.L
    Q = np.empty_like(S)
    Q[-1] = S[-1]
    Q[:-1] = S[:-1] - np.swapaxes(A, 1, 2) @ S[1:] @ (A - B @ L)
    return 0.5 * (Q + np.swapaxes(Q, 1, 2))
