"""Shared by the heat models' tests: run a whole test module on every step kernel."""

import pytest

from soc_cli.models import tridiag


@pytest.fixture(scope="module", autouse=True, params=tridiag.KERNELS)
def kernel(request):
    """Every test of the importing module runs once per kernel (numba skipped when absent)."""
    if request.param not in tridiag.available():
        pytest.skip("numba is not importable here")
    with tridiag.use_kernel(request.param):
        yield request.param


def run(model, x, u, steps):
    """``steps`` steps of ``model`` from a batch ``x (B, n_x)`` under the constant input ``u (B, n_u)``."""
    for k in range(steps):
        x = model.step(x, u, k)
    return x
