"""Batched box QP and receding-horizon MPC against scipy's BVLS, the LQR and dense problems."""

import numpy as np
import pytest
from scipy.linalg import block_diag, cholesky, solve_triangular
from scipy.optimize import lsq_linear

import soc_cli.numerics.control.boxqp as boxqp
from soc_cli.errors import NumericalError
from soc_cli.numerics.control.controllers import LQGController
from soc_cli.numerics.batching import rows_times
from soc_cli.numerics.control.lqg import kalman_gains, lqr_gains
from soc_cli.numerics.control.boxqp import BoxQP, solve_box_qp
from soc_cli.numerics.control.mpc import MPCController, condense, summarize
from soc_cli.numerics.linear import ROM, Gains


def _spd(rng, n, cond):
    """A random symmetric positive definite ``(n, n)`` with condition number ``cond``."""
    U, _ = np.linalg.qr(rng.standard_normal((n, n)))
    return (U * np.logspace(0, np.log10(cond), n)) @ U.T


def _bvls(H, g, lower, upper):
    """Each row by bounded least squares: with ``H = M'M``, ``0.5 x'Hx + g'x`` is
    ``0.5 ||M x + M^{-T} g||^2 + const``."""
    M = cholesky(H)
    out = np.empty_like(g)
    for i in range(g.shape[0]):
        b = -solve_triangular(M, g[i], trans="T")
        res = lsq_linear(M, b, bounds=(lower[i], upper[i]), method="bvls", tol=1e-15, max_iter=2000)
        assert res.status > 0, "scipy's BVLS did not converge: no truth to compare with"
        out[i] = res.x
    return out


def _problem(seed, n, rows, cond, shared_bounds=False):
    """QPs whose unconstrained minimizers leave the box in about half the coordinates, some
    coordinates unbounded on one or both sides."""
    rng = np.random.default_rng(seed)
    H = _spd(rng, n, cond)
    g = rng.standard_normal((rows, n)) * np.sqrt(cond)
    spread = np.abs(np.linalg.solve(H, g.T)).std()
    shape = (n,) if shared_bounds else (rows, n)
    lower = -spread * rng.uniform(0.05, 1.0, shape)
    upper = spread * rng.uniform(0.05, 1.0, shape)
    lower[..., 0] = -np.inf
    upper[..., 1] = np.inf
    lower[..., 2], upper[..., 2] = -np.inf, np.inf
    return H, g, lower, upper


def _assert_rows_close(x, truth, rel):
    """Every row within ``rel`` of its truth, relative to the row's largest entry."""
    err = np.abs(x - truth).max(axis=1) / np.abs(truth).max(axis=1)
    assert err.max() <= rel, f"largest relative error {err.max():.3g} (row {err.argmax()})"


def _assert_inside(x, lower, upper):
    assert np.all(x >= lower) and np.all(x <= upper)


# --- the box QP ------------------------------------------------------------------------------


@pytest.mark.parametrize("cond", [1.0, 1e2, 1e4])
@pytest.mark.parametrize("shared_bounds", [False, True])
def test_box_qp_matches_bvls(cond, shared_bounds):
    H, g, lower, upper = _problem(1, 24, 40, cond, shared_bounds)
    res = solve_box_qp(H, g, lower, upper)
    lo, up = np.broadcast_to(lower, g.shape), np.broadcast_to(upper, g.shape)
    truth = _bvls(H, g, lo, up)
    on_bound = (truth <= lo + 1e-9) | (truth >= up - 1e-9)
    assert on_bound.mean() > 0.2                                # many bounds are active
    _assert_rows_close(res.x, truth, 1e-7)
    _assert_inside(res.x, lo, up)
    assert res.converged.all() and np.all(res.residual <= 1e-8)


def test_box_qp_primal_fallback_matches_bvls(monkeypatch):
    """One PDAS iteration, then the primal active-set method must finish the job alone."""
    monkeypatch.setattr(boxqp, "_PDAS_ITER", 1)
    H, g, lower, upper = _problem(2, 24, 40, 1e4)
    res = solve_box_qp(H, g, lower, upper)
    assert res.iterations.max() > 3                              # the fallback did the work
    truth = _bvls(H, g, lower, upper)
    _assert_rows_close(res.x, truth, 1e-7)
    assert res.converged.all()


def test_box_qp_unconstrained_rows_are_the_exact_minimizer():
    rng = np.random.default_rng(3)
    H = _spd(rng, 30, 1e3)
    g = rng.standard_normal((100, 30))
    x_u = -np.linalg.solve(H, g.T).T
    lower = np.full(30, -1.0) * np.abs(x_u).max()
    lower[:5] = -np.inf
    upper = np.full(30, np.inf)
    tight = np.zeros((100, 30), dtype=bool)
    tight[::3, 7] = True                                       # every third row has an active bound
    up = np.where(tight, x_u - 1.0, upper)
    res = solve_box_qp(H, g, lower, up)
    free = ~tight.any(axis=1)
    assert np.all(res.iterations[free] == 0) and not res.constrained[free].any()
    np.testing.assert_allclose(res.x[free], x_u[free], rtol=0, atol=1e-12 * np.abs(x_u).max())
    assert np.all(res.x[tight] == up[tight])


def test_box_qp_fixed_coordinates_leave_the_reduced_problem():
    """lower = upper fixes a coordinate; with the others free the rest solves H_FF x_F = -(g + H_Fb b)."""
    rng = np.random.default_rng(9)
    H = _spd(rng, 12, 1e2)
    g = rng.standard_normal((50, 12))
    lower, upper = np.full(12, -np.inf), np.full(12, np.inf)
    fixed = np.array([1, 4, 5, 10])
    lower[fixed] = upper[fixed] = rng.standard_normal(4)
    res = solve_box_qp(H, g, lower, upper)
    free = np.setdiff1d(np.arange(12), fixed)
    x_F = -np.linalg.solve(H[np.ix_(free, free)], (g[:, free] + H[np.ix_(free, fixed)] @ lower[fixed]).T).T
    np.testing.assert_array_equal(res.x[:, fixed], np.broadcast_to(lower[fixed], (50, 4)))
    np.testing.assert_allclose(res.x[:, free], x_F, rtol=0, atol=1e-12 * np.abs(x_F).max())
    assert res.converged.all()


def test_box_qp_warm_start_reaches_the_same_solution():
    H, g, lower, upper = _problem(4, 20, 50, 1e2)
    cold = solve_box_qp(H, g, lower, upper)
    rng = np.random.default_rng(5)
    for x0 in (cold.x, cold.x + 0.3 * rng.standard_normal(cold.x.shape), np.zeros_like(g)):
        warm = solve_box_qp(H, g, lower, upper, x0)
        np.testing.assert_allclose(warm.x, cold.x, rtol=0, atol=1e-10 * np.abs(cold.x).max())
        assert warm.converged.all()
    assert solve_box_qp(H, g, lower, upper, cold.x).iterations.max() <= 1


@pytest.mark.parametrize("pdas_iter", [boxqp._PDAS_ITER, 1])
@pytest.mark.parametrize("warm", [False, True])
def test_box_qp_row_bits_do_not_depend_on_the_batch(monkeypatch, pdas_iter, warm):
    """Rows 0..99 at once, in two calls of 50, and rows 0..49 beside other rows: same bits."""
    monkeypatch.setattr(boxqp, "_PDAS_ITER", pdas_iter)
    H, g, lower, upper = _problem(6, 30, 150, 1e3)
    rng = np.random.default_rng(7)
    x0 = rng.standard_normal(g.shape) if warm else None
    qp = BoxQP(H)

    def solve(rows):
        return qp.solve(g[rows], lower[rows], upper[rows], None if x0 is None else x0[rows])

    whole = solve(np.arange(100))
    halves = [solve(np.arange(0, 50)), solve(np.arange(50, 100))]
    others = solve(np.r_[np.arange(50), np.arange(100, 150)])
    assert whole.iterations.max() > 2                          # the rows iterate differently
    for name in ("x", "iterations", "residual"):
        got = getattr(whole, name)
        np.testing.assert_array_equal(got, np.concatenate([getattr(h, name) for h in halves]))
        np.testing.assert_array_equal(got[:50], getattr(others, name)[:50])


def test_box_qp_reports_non_convergence_and_stays_feasible():
    H, g, lower, upper = _problem(8, 24, 60, 1e4)
    res = solve_box_qp(H, g, lower, upper, max_iter=1)
    assert not res.converged.all()
    assert np.all(res.residual[~res.converged] > 1e-8)
    assert np.all(res.iterations <= 1)
    _assert_inside(res.x, lower, upper)


def test_box_qp_rejects_bad_input():
    H = np.eye(3)
    g = np.zeros((4, 3))
    with pytest.raises(ValueError, match="g must have shape"):
        solve_box_qp(H, np.zeros((4, 2)), -1.0 * np.ones(3), np.ones(3))
    with pytest.raises(ValueError, match="lower must have shape"):
        solve_box_qp(H, g, -np.ones(2), np.ones(3))
    with pytest.raises(ValueError, match="lower <= upper"):
        solve_box_qp(H, g, np.ones(3), np.zeros(3))
    with pytest.raises(ValueError, match="x0 must have shape"):
        solve_box_qp(H, g, -np.ones(3), np.ones(3), np.zeros(3))
    with pytest.raises(NumericalError, match="not positive definite"):
        BoxQP(np.diag([1.0, -1.0, 1.0]))


# --- the MPC -------------------------------------------------------------------------------


def _tv_system(seed, N=12, r=4, n_u=2, n_y=2):
    """A random stable time-varying ROM with the LQR and Kalman gains designed on it."""
    rng = np.random.default_rng(seed)
    A = np.empty((N, r, r))
    for k in range(N):
        M = rng.standard_normal((r, r))
        A[k] = 0.95 * M / np.abs(np.linalg.eigvals(M)).max()
    B = rng.standard_normal((N, r, n_u))
    C = rng.standard_normal((N + 1, n_y, r))
    Q = np.einsum("kyi,kyj->kij", C, C) + 0.1 * np.eye(r)
    R = np.array([np.diag(rng.uniform(0.5, 2.0, n_u)) for _ in range(N)])
    L, S = lqr_gains(A, B, Q[:N], R, Q[N])
    W, V = 0.5 * np.eye(n_u), 0.1 * np.eye(n_y)
    K, _ = kalman_gains(A, B, C, W, V, np.eye(r))
    return dict(A=A, B=B, C=C, Q=Q, R=R, L=L, S=S, K=K, W=W, V=V)


@pytest.fixture(scope="module")
def tv():
    return _tv_system(11)


def _rom_gains(s, **change):
    s = {**s, **change}
    return ROM(A=s["A"], B=s["B"], C=s["C"]), Gains(L=s["L"], K=s["K"], S=s["S"], Q=s["Q"])


def _mpc(s, lower, upper, horizon, **kw):
    rom, gains = _rom_gains(s)
    return MPCController(rom, gains, s["R"], (lower, upper), horizon, 200, 1e-10, **kw)


def _stacked(A, B, k, end):
    """Prediction matrices by simulating unit inputs: ``da_{k+i} = Phi[i] da_k + Gam[i] U``."""
    r, n_u = B.shape[1:]
    n = (end - k) * n_u
    Phi, Gam = [np.eye(r)], [np.zeros((r, n))]
    for i, t in enumerate(range(k, end)):
        Phi.append(A[t] @ Phi[-1])
        step = A[t] @ Gam[-1]
        step[:, i * n_u:(i + 1) * n_u] += B[t]
        Gam.append(step)
    return np.array(Phi), np.array(Gam)


def test_condense_equals_the_stacked_quadratic(tv):
    A, B, Q, R, S = tv["A"], tv["B"], tv["Q"], tv["R"], tv["S"]
    k, end = 3, 8
    Hess, F = condense(A[k:end], B[k:end], Q[k:end], R[k:end], S[end])
    Phi, Gam = _stacked(A, B, k, end)
    W = [Q[t] for t in range(k, end)] + [S[end]]
    H_true = sum(G.T @ Wt @ G for G, Wt in zip(Gam[1:], W[1:])) + block_diag(*R[k:end])
    F_true = sum(G.T @ Wt @ P for G, Wt, P in zip(Gam[1:], W[1:], Phi[1:]))
    np.testing.assert_allclose(Hess, H_true, rtol=0, atol=1e-12 * np.abs(H_true).max())
    np.testing.assert_allclose(F, F_true, rtol=0, atol=1e-12 * np.abs(F_true).max())


@pytest.mark.parametrize("bound", [np.inf, 1e3])
def test_mpc_without_active_bounds_is_the_lqr(tv, bound):
    N, n_u = tv["B"].shape[0], tv["B"].shape[2]
    ctrl = _mpc(tv, np.full((N, n_u), -bound), np.full((N, n_u), bound), horizon=4)
    ctrl.reset(50)
    rng = np.random.default_rng(12)
    for k in (0, 1, 5, N - 4, N - 2, N - 1):
        ctrl.da_hat = rng.standard_normal((50, tv["A"].shape[1]))
        du = ctrl.control(k)
        lqr = -ctrl.da_hat @ tv["L"][k].T
        np.testing.assert_allclose(du, lqr, rtol=0, atol=1e-10 * np.abs(lqr).max())
        assert np.all(ctrl.last.iterations == 0)


def test_mpc_over_the_whole_horizon_is_the_constrained_lq_optimum(tv):
    """horizon >= N at k = 0: the plan is the constrained finite-horizon optimum, here as a
    bounded least-squares problem on prediction matrices built by simulation."""
    A, B, Q, R = tv["A"], tv["B"], tv["Q"], tv["R"]
    N, r, n_u = B.shape
    rng = np.random.default_rng(13)
    lower = -rng.uniform(0.1, 0.6, (N, n_u))
    upper = rng.uniform(0.1, 0.6, (N, n_u))
    ctrl = _mpc(tv, lower, upper, horizon=N + 5)
    runs = 20
    ctrl.reset(runs)
    ctrl.da_hat = 2.0 * rng.standard_normal((runs, r))
    du = ctrl.control(0)

    Phi, Gam = _stacked(A, B, 0, N)

    def root(M):
        w, V = np.linalg.eigh(M)
        return (V * np.sqrt(np.clip(w, 0, None))) @ V.T

    weights = [Q[t] for t in range(1, N)] + [Q[N]]
    M = np.vstack([root(Wt) @ G for Wt, G in zip(weights, Gam[1:])] + [block_diag(*[root(Ri) for Ri in R])])
    for i in range(runs):
        b = -np.concatenate([root(Wt) @ P @ ctrl.da_hat[i] for Wt, P in zip(weights, Phi[1:])]
                            + [np.zeros(N * n_u)])
        res = lsq_linear(M, b, bounds=(lower.ravel(), upper.ravel()), method="bvls", tol=1e-15, max_iter=2000)
        assert res.status > 0
        scale = np.abs(res.x).max()
        np.testing.assert_allclose(ctrl.last.x[i], res.x, rtol=0, atol=1e-7 * scale)
        np.testing.assert_allclose(du[i], res.x[:n_u], rtol=0, atol=1e-7 * scale)
    assert ctrl.last.constrained.mean() > 0.5


def _closed_loop(s, ctrl, runs, seed, lower, upper, batch):
    """The ROM as the plant: ``da' = A da + B (clip(du) + w)``, ``dy = C da + v``. Each run's
    noise comes from its own generator; returns the applied moves (N, runs, n_u) and costs."""
    A, B, C, Q, R = s["A"], s["B"], s["C"], s["Q"], s["R"]
    N, r, n_u = B.shape
    n_y = C.shape[1]
    gens = [np.random.default_rng([seed, i]) for i in range(runs)]
    x0 = np.array([g.standard_normal(r) for g in gens])
    w = np.array([g.standard_normal((N, n_u)) for g in gens]).transpose(1, 0, 2) @ np.sqrt(s["W"])
    v = np.array([g.standard_normal((N, n_y)) for g in gens]).transpose(1, 0, 2) @ np.sqrt(s["V"])
    moves = np.empty((N, runs, n_u))
    cost = np.empty(runs)
    for lo in range(0, runs, batch):
        rows = slice(lo, lo + batch)
        x = x0[rows]
        ctrl.reset(x.shape[0])
        J = np.zeros(x.shape[0])
        for k in range(N):
            du = np.clip(ctrl.control(k), lower[k], upper[k])
            moves[k, rows] = du
            J += (rows_times(x, Q[k]) * x).sum(axis=1) + (rows_times(du, R[k]) * du).sum(axis=1)
            x = rows_times(x, A[k]) + rows_times(du + w[k, rows], B[k])
            ctrl.update(k, du, rows_times(x, C[k + 1]) + v[k, rows])
        cost[rows] = J + (rows_times(x, Q[N]) * x).sum(axis=1)
    return moves, cost


@pytest.mark.parametrize("warm_start", [False, True])
def test_mpc_runs_are_batch_invariant_and_inside_the_bounds(tv, warm_start):
    N, n_u = tv["B"].shape[0], tv["B"].shape[2]
    lower, upper = np.full((N, n_u), -0.4), np.full((N, n_u), 0.3)
    upper[:, 1] = np.inf
    one, two = (_mpc(tv, lower, upper, horizon=5, warm_start=warm_start) for _ in range(2))
    whole, cost = _closed_loop(tv, one, 100, 21, lower, upper, batch=100)
    halves, cost2 = _closed_loop(tv, two, 100, 21, lower, upper, batch=50)
    np.testing.assert_array_equal(whole, halves)
    np.testing.assert_array_equal(cost, cost2)
    assert np.all(whole >= lower[:, None]) and np.all(whole <= upper[:, None])
    assert one.report() == two.report()                  # summed over the batches
    report = summarize(one.report(), 100)
    assert report["qp_constrained_fraction"] > 0.3 and report["qp_unconverged"] == 0
    assert report["qp_iterations_max"] >= 2


def test_mpc_beats_clipped_lqg_when_the_bounds_bind():
    s = _tv_system(31, N=30, r=4, n_u=2, n_y=2)
    s["A"] = s["A"] * 1.15                           # lightly unstable: saturation costs
    s["L"], s["S"] = lqr_gains(s["A"], s["B"], s["Q"][:-1], s["R"], s["Q"][-1])
    s["K"], _ = kalman_gains(s["A"], s["B"], s["C"], s["W"], s["V"], np.eye(4))
    N, n_u = s["B"].shape[0], s["B"].shape[2]
    lower, upper = np.full((N, n_u), -0.5), np.full((N, n_u), 0.5)
    lqg = LQGController(s["A"], s["B"], s["C"], s["L"], s["K"])
    moves, J_lqg = _closed_loop(s, lqg, 100, 5, lower, upper, batch=100)
    ctrl = _mpc(s, lower, upper, horizon=8)
    _, J_mpc = _closed_loop(s, ctrl, 100, 5, lower, upper, batch=100)
    assert np.mean(np.any(np.abs(moves) >= 0.5, axis=2)) > 0.3          # the bounds bind often
    assert J_mpc.mean() < 0.97 * J_lqg.mean()
    assert np.mean(J_mpc < J_lqg) > 0.5                                   # paired: most runs gain


def test_mpc_rejects_bad_input(tv):
    N, n_u = tv["B"].shape[0], tv["B"].shape[2]
    lo, up = -np.ones((N, n_u)), np.ones((N, n_u))
    with pytest.raises(ValueError, match="lower must have shape"):
        _mpc(tv, -np.ones((N + 1, n_u)), up, 3)
    with pytest.raises(ValueError, match="lower <= upper"):
        _mpc(tv, up, lo, 3)
    with pytest.raises(ValueError, match="horizon must be an integer"):
        _mpc(tv, lo, up, 0)
    with pytest.raises(ValueError, match=r"Gains: S must have shape \(13, 4, 4\), found \(12, 4, 4\)"):
        _rom_gains(tv, S=tv["S"][:-1])
    rom, gains = _rom_gains(tv)
    with pytest.raises(ValueError, match=r"MPCController: the gains do not fit the ROM: r = 4 \(ROM: 3\)"):
        MPCController(ROM(A=tv["A"][:, :3, :3], B=tv["B"][:, :3], C=tv["C"][:, :, :3]), gains, tv["R"], (lo, up),
                      3, 10, 1e-8)
    with pytest.raises(ValueError, match="MPCController: needs the gains' Q"):
        MPCController(rom, Gains(L=tv["L"], K=tv["K"], S=tv["S"]), tv["R"], (lo, up), 3, 10, 1e-8)
    with pytest.raises(NumericalError, match="breakdown at k="):
        MPCController(rom, gains, -tv["R"], (lo, up), 3, 10, 1e-8)


def test_a_gains_file_without_q_gets_the_weights_it_was_designed_with(tv):
    """gains.h5 written before it stored ``Q``: the MPC's stage weights come back from the
    Riccati recursion, equal to the Q the gains were designed with."""
    from soc_cli.numerics.control.weights import design_state_weights

    rom, new_gains = _rom_gains(tv)
    old = Gains(L=tv["L"], K=tv["K"], S=tv["S"])
    np.testing.assert_allclose(design_state_weights(rom, old), tv["Q"], rtol=1e-10, atol=1e-12 * np.abs(tv["Q"]).max())
    assert design_state_weights(rom, new_gains) is new_gains.Q
