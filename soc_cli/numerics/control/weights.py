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

__all__ = ["task_state_weight", "rom_state_weights", "design_state_weights", "pod_state_weight",
           "performance_weights", "SCHEDULES"]

SCHEDULES = ("constant", "task")


def task_state_weight(w: np.ndarray, n_x: int) -> np.ndarray:
    """``q_k = w_k / n_x`` (N+1,): the task's state term ``w_k mean_i dx_i^2`` is ``q_k ||dx||^2``."""
    return w / n_x


def rom_state_weights(C: np.ndarray, Q_y: np.ndarray, Q_f: np.ndarray, w: np.ndarray, schedule: str,
                      C_z: np.ndarray | None = None, n_x: int | None = None,
                      G: np.ndarray | None = None) -> np.ndarray:
    """The ROM's LQR state weights ``Q[k]`` (k < N) and ``Q[N] = Q_N``, shape (N+1, r, r).

    Sensors: ``Q_k = s_k C_k' Q_y C_k``, ``Q_N = s_N C_N' Q_f C_N`` with ``s_k = 1``
    (``schedule = "constant"``, ``docs/design.md`` "Conventions of the linear stages") or
    ``s_k = w_k / max w`` (``"task"``), ``w`` (N+1,) the task's state weight. Performance outputs
    ``z = U' dx`` (``C_z`` (N+1, r_z, r), U orthonormal) add the task's own weight on the field,
    ``w_k mean_i dx_i^2 ~ (w_k / n_x) ||z_k||^2``: ``+ (w_k / n_x) C_z,k' C_z,k`` at every k; with
    a per-state weight ``q`` (``w_k mean_i q_i dx_i^2``), ``G = U' diag(q) U`` (r_z, r_z) in
    between: ``+ (w_k / n_x) C_z,k' G C_z,k``.
    """
    if schedule not in SCHEDULES:
        raise ValueError(f"rom_state_weights: schedule must be one of {SCHEDULES}, found {schedule!r}")
    Ct = np.swapaxes(C, 1, 2)
    Q = np.empty((C.shape[0], C.shape[2], C.shape[2]))
    Q[:-1] = Ct[:-1] @ Q_y @ C[:-1]
    Q[-1] = Ct[-1] @ Q_f @ C[-1]
    if schedule == "task" and np.max(w) > 0:    # (all w_k = 0: a task on performance outputs only)
        Q *= (w / np.max(w))[:, None, None]
    if C_z is not None:
        Czt = np.swapaxes(C_z, 1, 2)
        Q += task_state_weight(w, n_x)[:, None, None] * (Czt @ C_z if G is None else Czt @ G @ C_z)
    return Q


def pod_state_weight(U: np.ndarray, q: np.ndarray | None) -> np.ndarray | None:
    """``G = U' diag(q) U`` (r_z, r_z) of a per-state weight ``q (n_x,)`` in POD coordinates
    ``z = U' dx``; None for a uniform weight (``U' U = I``)."""
    return None if q is None else U.T @ (q[:, None] * U)


def performance_weights(Q: np.ndarray, R: np.ndarray, C_z: np.ndarray, D_z: np.ndarray, W_z: np.ndarray,
                        s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The task's term on the model's performance outputs added to an LQR's weights.

    ``s_k (dz_k' W_z dz_k)`` with ``dz_k = C_z,k da_k + D_z,k du_k`` (k < N) is the LQ standard
    form: ``Q_k += s_k C_z,k' W_z C_z,k``, ``R_k = R + s_k D_z,k' W_z D_z,k`` and the cross term
    ``M_k = s_k C_z,k' W_z D_z,k``.

    Parameters
    ----------
    Q : (N+1, r, r) state weights (Q[N] the terminal one: untouched, z is charged at k < N)
    R : (n_u, n_u) the task's control weight
    C_z : (N+1, n_z, r); D_z : (N, n_z, n_u); W_z : (n_z, n_z); s : (N+1,) the schedule

    Returns
    -------
    Q (N+1, r, r), R (N, n_u, n_u), M (N, r, n_u)
    """
    N = D_z.shape[0]
    sk = s[:N, None, None]
    CW = np.swapaxes(C_z[:N], 1, 2) @ W_z            # (N, r, n_z)
    Q = Q.copy()
    Q[:N] += sk * (CW @ C_z[:N])
    M = sk * (CW @ D_z)
    R_k = R + sk * (np.swapaxes(D_z, 1, 2) @ W_z @ D_z)
    return Q, 0.5 * (R_k + np.swapaxes(R_k, 1, 2)), M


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


def degenerate_terminal(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, M: np.ndarray | None,
                        Q_N: np.ndarray):
    """The terminal weight and control weights that keep a degenerate task's loop bounded.

    The task's last step (``A_{N-1}``, ``B_{N-1}``, its stage weights ``Q_{N-1}``, ``R_{N-1}``,
    ``M_{N-1}``) is checked by :func:`~.exact_lqg.stabilizing_terminal_weight`: where a strictly
    unstable mode of ``A - B R^-1 M'`` carries no cost (``Q - M R^-1 M' = 0`` on it) and the
    terminal weight ``Q_N`` does not see it either, ``Q_N`` becomes ``Q_N +`` the stabilizing
    Riccati solution; a singular ``R`` gets the stated floor on its null space at every step (for
    the design only).

    Parameters
    ----------
    A : (N, r, r); B : (N, r, n_u); Q : (r, r) the last stage's state weight;
    R : (N, n_u, n_u) or (n_u, n_u); M : (N, r, n_u), (r, n_u) or None; Q_N : (r, r)

    Returns
    -------
    Q_N, R, note, floor : the terminal weight, the control weights (the input's own arrays where
        nothing was done), the one line saying what was found (None: nothing, the task's own
        weights stand) and the state-weight floor ``floor I`` for a recursion that breaks down
        (0 unless degenerate: ``1e-6 max(||Q||, ||M R^-1 M'||)``; on the modes no weight sees the
        cost-to-go is singular, and over a long horizon round-off can make it indefinite: ac4's
        ROM at k = 473 of 1000; the callers add it only then, :func:`with_floor`)
    """
    from .exact_lqg import stabilizing_terminal_weight

    R_last = R[-1] if R.ndim == 3 else R
    M_last = None if M is None else (M[-1] if M.ndim == 3 else M)
    found = stabilizing_terminal_weight(A[-1], B[-1], Q, R_last, M_last)
    if not found.degenerate:
        return Q_N, R, None, 0.0
    if found.R is not R_last and not np.array_equal(found.R, R_last):
        R = R + (found.R - R_last)
    if found.modes.size:
        lam, V = np.linalg.eig(A[-1] - B[-1] @ np.linalg.solve(found.R, (np.zeros_like(B[-1]) if M_last is None
                                                                          else M_last).T))
        unseen = np.isin(lam, found.modes)
        V = V[:, unseen] / np.linalg.norm(V[:, unseen], axis=0)
        seen = np.linalg.norm(Q_N @ V, axis=0) > 1e-8 * max(np.linalg.norm(Q_N, 2), np.linalg.norm(found.Q_N, 2))
        floor = _STATE_FLOOR_REL * _task_scale(Q, R_last, M_last)
        note = found.reason
        if not seen.all():
            return Q_N + found.Q_N, R, note, floor
        return Q_N, R, note.replace("terminal weight = the stabilizing Riccati solution",
                                    "the terminal weight sees them: kept"), floor
    return Q_N, R, found.reason, 0.0


# The degenerate task's state-weight floor relative to the task's own state weight.
_STATE_FLOOR_REL = 1e-6


def _task_scale(Q: np.ndarray, R: np.ndarray, M: np.ndarray | None) -> float:
    """``max(||Q||, ||M R^-1 M'||)`` (2-norms), the size of the stage's state weight (1 if 0)."""
    MRM = 0.0 if M is None else float(np.linalg.norm(M @ np.linalg.solve(R, M.T), 2))
    return max(float(np.linalg.norm(Q, 2)), MRM) or 1.0


def with_floor(solve, floor: float, note: str | None):
    """``solve(0.0)``, the LQR of a task as given; where that breaks down (``NumericalError``) and
    the task is degenerate (``floor > 0``, :func:`degenerate_terminal`), ``solve(floor)`` with
    the state-weight floor ``floor I`` added at every step, and the note says so. Returns
    ``(solve's result, note)``."""
    from ...errors import NumericalError

    try:
        return solve(0.0), note
    except NumericalError as err:
        if not floor:
            raise
        where = str(err).split(":")[1].strip() if str(err).count(":") >= 2 else "a breakdown"
        return solve(floor), f"{note}; state-weight floor {floor:.3g} I (without it: {where})"
