"""The test tiers, stated in one place (CONTRIBUTING.md "Tests").

``make test`` runs what is neither ``slow`` nor ``heavy`` (about two minutes on two cores);
``make test-heavy`` runs the ``heavy`` tier: real processes, signals, locks across namespaces,
TLS clusters, full disks, kills mid-publication and whole pipelines on the cube, minutes in
all. CI runs both. ``slow`` is the paper experiment end to end (``make test-paper``).
"""

from __future__ import annotations

from pathlib import Path

import pytest

# Whole files whose tests start real processes or pools, or run whole pipelines.
HEAVY_FILES = frozenset({
    "test_crash.py", "test_dask_security.py", "test_executor_sharing.py", "test_executors.py",
    "test_heat3d_run.py", "test_lifetime.py", "test_preflight.py", "test_rundir.py",
    "test_subprocess_model.py", "test_subprocess_v2.py",
})
# Single tests elsewhere that run a measurement-sized pipeline.
HEAVY_TESTS = frozenset({
    "test_output_bounds_held_by_mpc_through_the_cli",
})


def pytest_collection_modifyitems(config, items):
    heavy = pytest.mark.heavy
    for item in items:
        if Path(str(item.fspath)).name in HEAVY_FILES or item.originalname in HEAVY_TESTS:
            item.add_marker(heavy)
