"""The batched tridiagonal kernels and heat1d's fused step against dense solves, each other and themselves.

Truths: ``numpy.linalg.solve`` on each row's dense matrix; the LAPACK reference kernel (agreement
to 1e-12 relative: Thomas without pivoting against ``dgtsv``'s partial pivoting); the numba
kernel itself under a change of batch (bitwise: a row's bits must not depend on its neighbours).
"""

import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from soc_cli.errors import ModelError
from soc_cli.models import tridiag
from soc_cli.models.heat1d import Heat1D
from soc_cli.models.tridiag import solve_rows, use_kernel

HAVE_NUMBA = "numba" in tridiag.available()
needs_numba = pytest.mark.skipif(not HAVE_NUMBA, reason="numba is not importable here")
REL = 1e-12  # numba (no pivoting) against LAPACK (partial pivoting): rounding only


def dominant_rows(rng, R, n, swap=False):
    """``R`` random systems of size ``n``, diagonally dominant by rows.

    ``swap``: small diagonals next to large sub-diagonals in the following row, so that
    ``dgtsv``'s column pivoting swaps rows while Thomas does not.
    """
    lower = -rng.uniform(0.0, 1.0, (R, n))
    upper = -rng.uniform(0.0, 1.0, (R, n))
    if swap:
        scale = np.where(rng.random((R, n)) < 0.5, 1e-2, 30.0)
        lower *= scale
        upper *= scale
    diag = np.abs(lower) + np.abs(upper) + rng.uniform(0.01, 1.0, (R, n))
    rhs = rng.standard_normal((R, n)) * 10.0 ** rng.integers(-3, 4, (R, 1))
    return lower, diag, upper, rhs


def dense(lower, diag, upper):
    """Row ``k``'s dense matrix, written from the convention, not the code."""
    n = diag.size
    A = np.diag(diag)
    A[np.arange(1, n), np.arange(n - 1)] = lower[1:]
    A[np.arange(n - 1), np.arange(1, n)] = upper[:-1]
    return A


def kernels():
    return [pytest.param("numba", marks=needs_numba), "lapack"]


def rel_diff(a, b):
    return np.abs(a - b).max() / np.abs(b).max()


# --- solve_rows ---------------------------------------------------------------------------


@pytest.mark.parametrize("kernel", kernels())
@pytest.mark.parametrize("n", [1, 2, 3, 17])
@pytest.mark.parametrize("swap", [False, True])
def test_solve_rows_matches_dense_solves(kernel, n, swap):
    rng = np.random.default_rng(n)
    lower, diag, upper, rhs = dominant_rows(rng, 9, n, swap)
    with use_kernel(kernel):
        s = solve_rows(lower, diag, upper, rhs)
    for k in range(9):
        exact = np.linalg.solve(dense(lower[k], diag[k], upper[k]), rhs[k])
        np.testing.assert_allclose(s[k], exact, rtol=1e-12, atol=1e-13 * np.abs(exact).max())


@needs_numba
@settings(max_examples=40, deadline=None)
@given(R=st.integers(1, 80), n=st.integers(1, 60), seed=st.integers(0, 2**32 - 1), swap=st.booleans())
def test_numba_and_lapack_kernels_agree(R, n, seed, swap):
    lower, diag, upper, rhs = dominant_rows(np.random.default_rng(seed), R, n, swap)
    with use_kernel("numba"):
        a = solve_rows(lower, diag, upper, rhs)
    with use_kernel("lapack"):
        b = solve_rows(lower, diag, upper, rhs)
    assert rel_diff(a, b) <= REL


@needs_numba
@settings(max_examples=25, deadline=None)
@given(R=st.integers(2, 100), n=st.integers(1, 40), seed=st.integers(0, 2**32 - 1))
def test_numba_solve_rows_bits_do_not_depend_on_the_batch(R, n, seed):
    rng = np.random.default_rng(seed)
    system = dominant_rows(rng, R, n, swap=True)
    perm = rng.permutation(R)
    with use_kernel("numba"):
        whole = solve_rows(*system)
        permuted = solve_rows(*(a[perm] for a in system))
        k = int(rng.integers(R))
        alone = solve_rows(*(a[k:k + 1] for a in system))
    assert np.array_equal(permuted, whole[perm])
    assert np.array_equal(alone[0], whole[k])


@pytest.mark.parametrize("kernel", kernels())
def test_solve_rows_ignores_the_corner_entries_and_keeps_its_inputs(kernel):
    rng = np.random.default_rng(1)
    lower, diag, upper, rhs = dominant_rows(rng, 4, 6)
    copies = [a.copy() for a in (lower, diag, upper, rhs)]
    with use_kernel(kernel):
        s = solve_rows(lower, diag, upper, rhs)
        lower2, upper2 = lower.copy(), upper.copy()
        lower2[:, 0], upper2[:, -1] = 1e30, -1e30
        assert np.array_equal(solve_rows(lower2, diag, upper2, rhs), s)
        for a, c in zip((lower, diag, upper, rhs), copies):
            assert np.array_equal(a, c)
        out = rhs.copy()
        assert solve_rows(lower, diag, upper, out, out=out) is out  # in place, on the rhs
        assert np.array_equal(out, s)
        assert solve_rows(*(a[:0] for a in (lower, diag, upper, rhs))).shape == (0, 6)


def test_solve_rows_rejects_mismatched_shapes():
    a = np.ones((3, 5))
    with pytest.raises(ValueError, match=r"upper must have shape \(R, n\) = \(3, 5\).*\(3, 4\)"):
        solve_rows(a, a, np.ones((3, 4)), a)
    with pytest.raises(ValueError, match="out must be"):
        solve_rows(a, a, a, a, out=np.ones((5, 3)))


# --- which kernel -------------------------------------------------------------------------


def test_kernel_names_resolve_and_bad_ones_are_errors(monkeypatch):
    assert tridiag._resolve("lapack") == tridiag._resolve(" LAPACK ") == "lapack"
    assert tridiag._resolve(None) == tridiag._resolve("auto") == ("numba" if HAVE_NUMBA else "lapack")
    with pytest.raises(ModelError, match=r"SOC_KERNEL='fortran': expected one of auto, numba, lapack"):
        tridiag._resolve("fortran")
    monkeypatch.setattr(tridiag, "_active", None)
    monkeypatch.setenv("SOC_KERNEL", "lapack")
    assert tridiag.kernel() == "lapack"
    with use_kernel("auto") as name:
        assert tridiag.kernel() == name
    assert tridiag.kernel() == "lapack"  # restored


def test_without_numba_auto_is_lapack_silently_and_numba_is_an_error(monkeypatch):
    monkeypatch.setattr(tridiag, "_numba", lambda: (None, "ImportError: no module named 'numba'"))
    monkeypatch.setattr(tridiag, "_active", None)
    monkeypatch.delenv("SOC_KERNEL", raising=False)
    model = Heat1D(n=12)
    x = np.full((2, 12), 120.0)
    out = model.step(x, np.ones((2, model.n_u)), 0)
    assert tridiag.kernel() == "lapack" and out.shape == (2, 12)
    with pytest.raises(ModelError, match=r"SOC_KERNEL=numba, but numba cannot be imported \(ImportError"):
        tridiag._resolve("numba")


def test_importing_the_models_does_not_import_numba():
    code = "import sys, soc_cli.models.heat1d; assert 'numba' not in sys.modules, 'numba imported'"
    subprocess.run([sys.executable, "-c", code], check=True)


# --- heat1d: the fused compiled step against the numpy/LAPACK reference ---------------------


def heat_case(seed, n, B, **params):
    model = Heat1D(n=n, heater_nodes=[0, n // 2, n - 1], **params)
    rng = np.random.default_rng(seed)
    x = rng.uniform(0.0, 300.0, (B, n))  # cold rows reach the K floor, hot ones K_T's slope
    u = rng.uniform(-5.0, 20.0, (B, model.n_u))
    return model, x, u


@needs_numba
@pytest.mark.parametrize("n, B", [(3, 1), (7, 5), (25, 33), (100, 100), (1000, 40)])
@pytest.mark.parametrize("params", [{}, dict(dt=20.0, K_T=2.0), dict(eta=0.0, K_x=0.0, K_T=0.0), dict(dt=1e-3)])
def test_fused_step_matches_the_lapack_reference(n, B, params):
    model, x, u = heat_case(n + B, n, B, **params)
    xa, xb = x, x
    for k in range(5):
        # Rounding differences grow with the condition number, kappa_inf <= 1 + 4 r_max / (1 + eta dt)
        # by row dominance; it matters only for a stiff step (dt = 20 s at n = 1000: r ~ 1e6).
        r_max = model.dt / model.dx**2 * model.diffusivity(xb).max()
        kappa = 1.0 + 4.0 * r_max / (1.0 + model.eta * model.dt)
        with use_kernel("numba"):
            xa = model.step(xa, u, k)
        with use_kernel("lapack"):
            xb = model.step(xb, u, k)
        assert rel_diff(xa, xb) <= max(REL, 4 * np.finfo(float).eps * kappa)


@needs_numba
@pytest.mark.parametrize("n, B", [(5, 3), (100, 70), (1000, 45)])
def test_fused_step_is_the_reference_system_solved_without_pivoting_bitwise(n, B):
    # The fused kernel builds heat1d's rows itself (K, heater sum, Dirichlet term): built by the
    # numpy reference and solved by the generic kernel, they give the same bits. This also pins
    # the order of the heater sum.
    model, x, u = heat_case(7, n, B)
    with use_kernel("numba"):
        assert np.array_equal(model.step(x, u, 0), solve_rows(*model._system(x, u)))


@needs_numba
@pytest.mark.parametrize("n, B", [(25, 70), (100, 65), (1000, 44)])  # more rows than lanes
def test_fused_step_bits_do_not_depend_on_the_batch(n, B):
    model, x, u = heat_case(3, n, B)
    perm = np.random.default_rng(0).permutation(B)
    with use_kernel("numba"):
        whole = model.step(x, u, 0)
        assert np.array_equal(model.step(x[perm], u[perm], 0), whole[perm])
        for b in (0, B // 2, B - 1):
            assert np.array_equal(model.step(x[b:b + 1], u[b:b + 1], 0)[0], whole[b])


@needs_numba
def test_fused_step_takes_any_memory_layout():
    model, x, u = heat_case(5, 30, 6)
    with use_kernel("numba"):
        ref = model.step(x, u, 0)
        assert np.array_equal(model.step(np.asfortranarray(x), u[:, :], 0), ref)
        assert np.array_equal(model.step(np.hstack([x, x])[:, :30], np.asfortranarray(u), 0), ref)
        assert model.step(x[:0], u[:0], 0).shape == (0, 30)


@pytest.mark.parametrize("kernel", kernels())
def test_step_rejects_wrong_shapes_before_the_kernel(kernel):
    model = Heat1D(n=10)
    with use_kernel(kernel), pytest.raises(ModelError, match=r"x \(B, 10\) and u \(B, 5\), got \(2, 10\) and \(2, 6\)"):
        model.step(np.zeros((2, 10)), np.zeros((2, 6)), 0)
    with use_kernel(kernel), pytest.raises(ModelError, match="got \\(3, 10\\) and \\(2, 5\\)"):
        model.step(np.zeros((3, 10)), np.zeros((2, 5)), 0)
