"""The built-in models' steps split over threads (soc_cli.models.threads).

The truth is the step of each rollout alone: a one-row call is never split, so every split batch
must give those rows bit for bit, whatever the thread count and the split's sizes.
"""

import os
import threading
import time

import numpy as np
import pytest

from soc_cli.errors import ConfigError
from soc_cli.models import build_model, tridiag
from soc_cli.numerics import threads


@pytest.fixture
def split_everything(monkeypatch):
    """Split any batch of two or more rollouts, and every pass (the thresholds are for speed only)."""
    for name in ("MIN_UPDATES", "READ_UPDATES", "COPY_UPDATES", "PRODUCT_UPDATES"):
        monkeypatch.setattr(threads, name, 1)


MODELS = [
    ("heat1d", {"n": 40}),
    ("heat2d", {"n": 12}),
    ("heat3d", {"n": 6}),
]


@pytest.mark.skipif("numba" not in tridiag.available(), reason="numba is not installed")
@pytest.mark.parametrize("name,params", MODELS)
@pytest.mark.parametrize("count", [2, 3, 5])
def test_split_batch_rows_are_the_single_rollouts_bitwise(split_everything, name, params, count):
    model = build_model({"name": name, "params": params})
    rng = np.random.default_rng(7)
    B = 7
    x = model.initial_state()[None] + rng.normal(0.0, 30.0, (B, model.n_x))
    u = rng.uniform(0.0, 20.0, (B, model.n_u))
    with tridiag.use_kernel("numba"):
        alone = np.concatenate([model.step(x[i:i + 1], u[i:i + 1], 3) for i in range(B)])
        with threads.use_threads(count):
            split = model.step(x, u, 3)
    assert np.array_equal(split, alone)


def test_ranges_cover_the_rollouts_once_and_in_order(split_everything):
    seen = []
    lock = threading.Lock()

    def call(lo, hi):
        with lock:
            seen.append((lo, hi))

    with threads.use_threads(3):
        threads.over_ranges(call, 10, 1)
    assert sorted(seen) == [(0, 4), (4, 7), (7, 10)]
    seen.clear()
    with threads.use_threads(4):
        threads.over_ranges(call, 2, 1)      # never more parts than rollouts
    assert sorted(seen) == [(0, 1), (1, 2)]
    seen.clear()
    with threads.use_threads(3):
        threads.over_ranges(call, 1000, 1, align=64)     # inner bounds on multiples of 64
    assert sorted(seen) == [(0, 320), (320, 640), (640, 1000)]
    seen.clear()
    with threads.use_threads(3):
        threads.over_ranges(call, 100, 1, align=64)      # a part that would be empty is dropped
    assert sorted(seen) == [(0, 64), (64, 100)]
    assert threads.ranges(0, 3, align=64) == [(0, 0)] == threads.ranges(0, 1)   # nothing: one empty call


def test_small_batches_stay_on_the_calling_thread():
    callers = []
    with threads.use_threads(2):
        threads.over_ranges(lambda lo, hi: callers.append((threading.get_ident(), lo, hi)), 4,
                              threads.MIN_UPDATES // 4)   # 2 x MIN_UPDATES / 2 per part: too small
    assert callers == [(threading.get_ident(), 0, 4)]
    callers.clear()
    with threads.use_threads(2):
        threads.over_ranges(lambda lo, hi: callers.append((threading.get_ident(), lo, hi)), 4,
                              threads.MIN_UPDATES // 2)
    assert sorted(c[1:] for c in callers) == [(0, 2), (2, 4)]
    assert len({c[0] for c in callers}) == 2


def test_an_error_in_a_helper_is_raised_after_every_range_is_done(split_everything):
    finished = []

    def call(lo, hi):
        if lo > 0:
            raise FloatingPointError(f"rows {lo}..{hi}")
        time.sleep(0.05)
        finished.append(lo)

    with threads.use_threads(2), pytest.raises(FloatingPointError, match="rows 2..4"):
        threads.over_ranges(call, 4, 1)
    assert finished == [0]


def test_helper_threads_cpu_time_is_counted(split_everything):
    def busy(lo, hi):
        t0 = time.thread_time()
        while time.thread_time() - t0 < 0.02:
            pass

    before = threads.helper_cpu_seconds()
    with threads.use_threads(2):
        threads.over_ranges(busy, 2, 1)
    assert threads.helper_cpu_seconds() - before >= 0.015


@pytest.mark.parametrize("value", ["0", "-1", "two", "1.5"])
def test_a_bad_thread_count_names_the_variable(monkeypatch, value):
    monkeypatch.setenv("SOC_MODEL_THREADS", value)
    monkeypatch.setattr(threads, "_count", None)
    with pytest.raises(ConfigError, match=r"SOC_MODEL_THREADS=.*expected auto or a positive integer"):
        threads.thread_count()


def test_the_thread_count_comes_from_the_environment(monkeypatch):
    monkeypatch.setattr(threads, "_count", None)
    monkeypatch.setenv("SOC_MODEL_THREADS", "3")
    assert threads.thread_count() == 3
    monkeypatch.setattr(threads, "_count", None)
    monkeypatch.setenv("SOC_MODEL_THREADS", "auto")
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    assert threads.thread_count() == cores


@pytest.mark.parametrize("count", [1, 2, 3])
def test_the_finiteness_check_on_threads_finds_a_bad_value_anywhere(split_everything, count):
    from soc_cli.numerics import jit

    a = np.random.default_rng(0).standard_normal((7, 11))
    with threads.use_threads(count):
        assert jit.all_finite(a) is True
        for bad in (np.nan, np.inf, -np.inf):
            for i in (0, 38, a.size - 1):      # in the first, a middle and the last part
                b = a.copy()
                b.flat[i] = bad
                assert jit.all_finite(b) is bool(np.isfinite(b).all()) is False


def test_a_split_inside_a_helper_runs_inline_instead_of_waiting_on_the_pool(split_everything):
    seen = []

    def outer(i):
        threads.in_parts(lambda j: seen.append((i, j)), 2)   # would deadlock a saturated pool

    with threads.use_threads(2):
        threads.in_parts(outer, 2)
    assert sorted(seen) == [(0, 0), (0, 1), (1, 0), (1, 1)]


def test_each_pass_is_split_only_above_its_own_threshold(monkeypatch):
    """A read-only pass (jit.all_finite), a copy (jit.copy_finite) and the EnKF's products split
    where each thread gets their own minimum (threads.READ_UPDATES, COPY_UPDATES,
    PRODUCT_UPDATES), not MIN_UPDATES: at heat2d_100's sizes they stay on one thread, where the
    hand-off cost more than it saved."""
    from soc_cli.numerics import jit
    from soc_cli.numerics.planning import enkf

    splits = []
    real = threads.in_parts
    monkeypatch.setattr(threads, "in_parts", lambda call, parts: (splits.append(parts), real(call, parts))[1])
    with threads.use_threads(2):
        x = np.ones((118, 10_000))
        assert jit.all_finite(x) and jit.copy_finite(np.empty((50, 10_000)), x[:50])
        Ax, Ay, gain_in = np.ones((1, 20, 10_000)), np.ones((1, 20, 9)), np.ones((1, 9, 20))
        enkf.member_update(Ax, Ay, gain_in)
        assert splits == [1, 1, 1]
        splits.clear()
        assert jit.copy_finite(np.empty((250, 10_000)), np.ones((250, 10_000)))      # 2.5 M: split
        monkeypatch.setattr(threads, "READ_UPDATES", 1 << 19)
        assert jit.all_finite(x)                                                     # 1.18 M: now split
        monkeypatch.setattr(threads, "PRODUCT_UPDATES", 1 << 19)
        enkf.member_update(Ax, Ay, gain_in)
        assert splits == [2, 2, 2]
