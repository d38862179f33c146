"""Recycled step outputs and workspaces (soc_cli/numerics/buffers.py).

The truths: an array still held anywhere (directly or through a view) is never handed out
again; a free one is; and the models' compiled steps give the bits of fresh arrays when every
array they are handed is poisoned with NaN or huge numbers (their kernels write before reading).
"""

import gc
import weakref

import numpy as np
import pytest

from soc_cli.models import build_model, tridiag
from soc_cli.numerics import buffers, threads


def test_an_array_is_handed_out_again_only_once_dropped():
    rec = buffers.Recycler()
    a = rec.empty((3, 4))
    b = rec.empty((3, 4))
    assert b is not a                      # a is held here
    view = a[1:]
    a_id = id(a)
    del a
    c = rec.empty((3, 4))
    assert id(c) != a_id                   # a is still held through its view
    del view
    d = rec.empty((3, 4))
    assert id(d) == a_id                   # now free: the same memory again
    assert d.shape == (3, 4) and d.dtype == np.float64


def test_a_free_array_of_another_shape_is_let_go():
    rec = buffers.Recycler()
    a = rec.empty((5,))
    gone = weakref.ref(a)
    del a
    rec.empty((6,))
    gc.collect()
    assert gone() is None


def test_release_lets_go_of_the_free_arrays_only():
    rec = buffers.Recycler()
    held = rec.empty((2, 2))
    free = rec.empty((2, 2))
    free_ref = weakref.ref(free)
    del free
    buffers.release()
    gc.collect()
    assert free_ref() is None
    assert rec.empty((2, 2)) is not held   # held stays tracked, and is not handed out


def test_a_lasting_recyclers_free_array_stays_until_the_stage_ends():
    """Within a stage (release()) a lasting recycler keeps its free array for the next request;
    release(lasting=True), at the stage's end, lets it go. zeros() gives zeros on a reused one."""
    rec = buffers.Recycler(keep=1, lasting=True)
    a = rec.zeros((3, 5))
    assert not a.any()
    a[:] = np.nan
    a_id, a_ref = id(a), weakref.ref(a)
    del a
    buffers.release()
    gc.collect()
    assert a_ref() is not None                 # kept through a within-stage release
    b = rec.zeros((3, 5))
    assert id(b) == a_id and not b.any()       # the same memory, zeroed
    del b
    buffers.release(lasting=True)
    gc.collect()
    assert a_ref() is None


def test_workspaces_of_different_shapes_do_not_evict_each_other():
    ws = buffers.Workspaces()
    a, b = ws.empty((4,)), ws.empty((7,))
    ids = id(a), id(b)
    del a, b
    assert (id(ws.empty((4,))), id(ws.empty((7,)))) == ids


def test_a_copied_model_gets_recyclers_of_its_own():
    import copy
    import pickle

    rec = buffers.Recycler(keep=3)
    for clone in (copy.deepcopy(rec), pickle.loads(pickle.dumps(rec))):
        assert isinstance(clone, buffers.Recycler) and clone is not rec and clone.keep == 3


@pytest.mark.skipif("numba" not in tridiag.available(), reason="numba is not installed")
@pytest.mark.parametrize("name,params", [("heat1d", {"n": 30}), ("heat2d", {"n": 9}), ("heat3d", {"n": 5})])
@pytest.mark.parametrize("fill", [np.nan, 1e300])
def test_steps_on_poisoned_recycled_arrays_give_the_fresh_bits(monkeypatch, name, params, fill):
    rng = np.random.default_rng(3)
    model = build_model({"name": name, "params": params})
    x0 = model.initial_state()[None] + rng.normal(0.0, 20.0, (4, model.n_x))
    u = rng.uniform(0.0, 20.0, (4, model.n_u))

    def trajectory():
        x, out = x0, []
        for k in range(5):
            x = model.step(x, u, k)
            out.append(x.copy())
        return np.array(out)

    with tridiag.use_kernel("numba"):
        monkeypatch.setattr(buffers.Recycler, "empty", lambda self, shape: np.empty(shape))
        fresh = trajectory()
        monkeypatch.undo()
        handed = []
        original = buffers.Recycler.empty

        def poisoned(self, shape):
            array = original(self, shape)
            array.fill(fill)
            handed.append(id(array))
            return array

        monkeypatch.setattr(buffers.Recycler, "empty", poisoned)
        recycled = trajectory()
    assert np.array_equal(recycled, fresh)
    assert len(set(handed)) < len(handed)      # arrays were reused, not only made


@pytest.mark.parametrize("fault_bytes", [0, 1 << 40])      # every array faulted in (zeros written), or none
@pytest.mark.parametrize("count", [1, 3])
def test_zeros_are_zeros_whether_new_faulted_or_reused(monkeypatch, fault_bytes, count):
    """A new array's memory poisoned with NaN (np.empty's contents are arbitrary): a recycler's
    zeros() is zeros when new (faulted in on the threads, or not) and when reused."""
    real_empty = np.empty
    monkeypatch.setattr(buffers.np, "empty", lambda shape, *a, **k: real_empty(shape, *a, **k) * np.nan
                        if not a and not k else real_empty(shape, *a, **k))
    monkeypatch.setattr(buffers, "FAULT_BYTES", fault_bytes)
    recycler = buffers.Recycler(keep=2)
    with threads.use_threads(count):
        first = recycler.zeros((300, 1001))
        assert first.shape == (300, 1001) and first.dtype == np.float64
        assert not np.any(first)
        first.fill(np.nan)
        del first
        again = recycler.zeros((300, 1001))           # the same array, handed out again
        assert not np.any(again)
        fresh = buffers.fresh((7, 5))
        assert fresh.shape == (7, 5) and fresh.dtype == np.float64 and fresh.flags.c_contiguous
