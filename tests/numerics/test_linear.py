"""The linear stages' values, their one family of checks, and the one room of the LQR's Q."""

import numpy as np
import pytest

from soc_cli.errors import NumericalError
from soc_cli.numerics import validation as check
from soc_cli.numerics.control.lqg import kalman_gains, lqr_gains
from soc_cli.numerics.control.weights import design_state_weights, rom_state_weights, task_state_weight
from soc_cli.numerics.linear import ROM, Gains, Nominal, NoiseModel, rom_markov

N, R_, N_U, N_Y = 6, 3, 2, 2


def _rom(**change):
    rng = np.random.default_rng(0)
    parts = dict(A=0.5 * rng.standard_normal((N, R_, R_)), B=rng.standard_normal((N, R_, N_U)),
                 C=rng.standard_normal((N + 1, N_Y, R_)))
    return ROM(**{**parts, **change})


def test_messages_name_the_matrix_and_the_expected_and_found_shapes():
    with pytest.raises(ValueError, match=r"^ROM: C must have shape \(7, n_y, 3\), found \(6, 2, 3\)$"):
        _rom(C=np.zeros((N, N_Y, R_)))
    with pytest.raises(ValueError, match=r"^ROM: B must have shape \(6, 3, n_u\), found \(6, 2, 2\)$"):
        _rom(B=np.zeros((N, 2, N_U)))
    with pytest.raises(ValueError, match=r"^ROM: C_z must have shape \(7, n_z, 3\), found \(7, 4\)$"):
        _rom(C_z=np.zeros((N + 1, 4)))
    with pytest.raises(ValueError, match="pod_basis is given without C_z"):
        _rom(pod_basis=np.zeros((10, 4)))
    with pytest.raises(ValueError, match=r"^ROM: pod_basis must have shape \(n_x, 4\), found \(10, 3\)$"):
        _rom(C_z=np.zeros((N + 1, 4, R_)), pod_basis=np.zeros((10, 3)))
    with pytest.raises(ValueError, match=r"^Nominal: y must have shape \(7, n_y\), found \(6, 2\)$"):
        Nominal(u=np.zeros((N, N_U)), y=np.zeros((N, N_Y)))
    with pytest.raises(ValueError, match=r"^Gains: K must have shape \(7, 3, n_y\), found \(7, 2, 2\)$"):
        Gains(L=np.zeros((N, N_U, R_)), K=np.zeros((N + 1, 2, N_Y)))
    with pytest.raises(ValueError, match=r"^NoiseModel: V must be square, found \(2, 3\)$"):
        NoiseModel(W=np.eye(2), V=np.zeros((2, 3)), initial_var=np.zeros(4))
    # the numerics' entry points speak the same way
    with pytest.raises(ValueError, match=r"^kalman_gains: C must have shape \(7, n_y, 3\), found \(7, 2, 4\)$"):
        kalman_gains(_rom().A, _rom().B, np.zeros((N + 1, N_Y, 4)), np.eye(N_U), np.eye(N_Y), np.eye(R_))
    with pytest.raises(ValueError, match=r"^lqr_gains: R must have shape \(2, 2\) or \(6, 2, 2\), found \(3, 3\)$"):
        lqr_gains(_rom().A, _rom().B, np.eye(R_), np.eye(3), np.eye(R_))
    assert check.shape_text((5,), ("n",)) == "(5,)" and check.shape_text((None, 2), ("R", "n")) == "(R, 2)"


def test_values_keep_the_arrays_they_are_given():
    """No copy: a value built from an artifact holds the artifact's own bits (and memory)."""
    rom = _rom()
    A = rom.A
    assert ROM(A=A, B=rom.B, C=rom.C).A is A
    u, y, x = np.zeros((N, N_U)), np.ones((N + 1, N_Y)), np.ones((N + 1, 4))
    nominal = Nominal(u=u, y=y, x=x)
    assert nominal.u is u and nominal.states is x
    with pytest.raises(ValueError, match="built without it"):
        Nominal(u=u, y=y).states


def test_the_rom_markov_map_is_the_product_of_its_matrices():
    rom = _rom(C_z=np.random.default_rng(1).standard_normal((N + 1, 4, R_)))
    h = rom.markov()
    k, j = 5, 2
    truth = rom.C[k] @ rom.A[k - 1] @ rom.A[k - 2] @ rom.B[j]
    np.testing.assert_allclose(h[k, j], truth, rtol=1e-13)
    assert np.all(h[2, 2:] == 0)
    np.testing.assert_allclose(rom.markov(performance=True)[k, j], rom.C_z[k] @ rom.A[k - 1] @ rom.A[k - 2] @ rom.B[j],
                               rtol=1e-13)
    np.testing.assert_array_equal(h, rom_markov(rom.A, rom.B, rom.C))
    with pytest.raises(ValueError, match="no performance outputs"):
        _rom().markov(performance=True)


def test_gains_that_do_not_fit_the_rom_are_named():
    rom = _rom()
    gains = Gains(L=np.zeros((N, N_U, R_ + 1)), K=np.zeros((N + 1, R_ + 1, N_Y)))
    with pytest.raises(ValueError, match=r"^X: the gains do not fit the ROM: r = 4 \(ROM: 3\)$"):
        gains.check_fits(rom, "X")
    with pytest.raises(ValueError, match="needs the gains' S, P"):
        gains.require("X", "S", "P")


def test_the_noise_square_roots_reproduce_the_covariances():
    W = np.array([[2.0, 0.3], [0.3, 1.0]])
    noise = NoiseModel(W=W, V=0.5 * np.eye(3), initial_var=np.array([0.0, 4.0]))
    np.testing.assert_allclose(noise.W_sqrt @ noise.W_sqrt.T, W, rtol=1e-14)
    np.testing.assert_allclose(noise.V_sqrt @ noise.V_sqrt.T, 0.5 * np.eye(3), rtol=1e-14)
    np.testing.assert_array_equal(noise.initial_std, [0.0, 2.0])
    with pytest.raises(ValueError, match="initial_var must be >= 0"):
        NoiseModel(W=W, V=np.eye(1), initial_var=np.array([-1.0]))


def test_the_finite_check_names_the_first_bad_step():
    A = np.zeros((4, 2, 2))
    A[2, 0, 1] = np.nan
    with pytest.raises(NumericalError, match=r"routine: A\[k=2\] is not finite"):
        check.finite("routine", "A", A, per_step=True)


def test_a_complete_pod_basis_carries_the_tasks_weight_exactly():
    """With ``z = U' dx`` for a complete orthonormal ``U`` (``C_z = U'``, the model the state itself)
    and no sensor weight, the ROM's weights are the oracle's ``(w_k / n_x) I``: the same room."""
    n_x = 5
    U = np.linalg.qr(np.random.default_rng(2).standard_normal((n_x, n_x)))[0]
    w = np.array([0.0, 0.01, 0.01, 1.0, 1.0, 1.0, 1.0])
    C_z = np.repeat(U.T[None], N + 1, axis=0)
    Q = rom_state_weights(np.zeros((N + 1, N_Y, n_x)), np.eye(N_Y), np.eye(N_Y), w, "constant", C_z, n_x)
    np.testing.assert_allclose(Q, w[:, None, None] / n_x * np.eye(n_x), rtol=1e-13, atol=1e-16)
    np.testing.assert_array_equal(task_state_weight(w, n_x), w / n_x)


def test_the_task_schedule_scales_the_sensor_weight_by_w_over_its_maximum():
    rom = _rom()
    w = np.linspace(0.0, 2.0, N + 1)
    Q_y, Q_f = np.diag([1.0, 3.0]), np.diag([2.0, 0.5])
    Q = rom_state_weights(rom.C, Q_y, Q_f, w, "task")
    for k in (1, N - 1):
        np.testing.assert_allclose(Q[k], w[k] / 2.0 * rom.C[k].T @ Q_y @ rom.C[k], rtol=1e-13)
    np.testing.assert_allclose(Q[N], rom.C[N].T @ Q_f @ rom.C[N], rtol=1e-13)
    with pytest.raises(ValueError, match="schedule must be one of"):
        rom_state_weights(rom.C, Q_y, Q_f, w, "sometimes")


def test_the_design_weights_come_back_from_the_riccati_recursion():
    rom = _rom()
    Q = rom_state_weights(rom.C, np.eye(N_Y), np.eye(N_Y), np.ones(N + 1), "constant")
    L, S = lqr_gains(rom.A, rom.B, Q[:-1], np.eye(N_U), Q[-1])
    K, P = kalman_gains(rom.A, rom.B, rom.C, np.eye(N_U), np.eye(N_Y), np.zeros((R_, R_)))
    np.testing.assert_allclose(design_state_weights(rom, Gains(L=L, K=K, S=S, P=P)), Q, rtol=1e-9,
                               atol=1e-12 * np.abs(Q).max())
