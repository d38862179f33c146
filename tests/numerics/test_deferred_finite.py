"""A checked model's finiteness test left to the caller's own pass (CheckedModel.step(finite_later=True)
and confirm_finite): the same error, at the same step, as the model's own test.

evaluate's sweep, optimize's EnKF analysis and identify's copy back each read a step's result
anyway; their pass proves it finite instead of a pass of the model's check. The truth here is
the message a plain ``step`` gives for the same call (the check itself), and the step at which
the state is poisoned.
"""

import numpy as np
import pytest

from soc_cli.errors import ModelError, NumericalError
from soc_cli.models import CheckedModel
from soc_cli.numerics.cost import TaskCost
from soc_cli.numerics.control.controllers import OpenLoop
from soc_cli.numerics.identification.markov import impulse_experiments
from soc_cli.numerics.planning.enkf import draw_noise, propagate
from tests.numerics.runs import simulate_arrays

N = 8
BAD_STATE = 7


class Poisoned:
    """``x' = 0.9 x + B u`` on 8 states, ``y`` = the first two; at step ``bad_k`` the state
    ``BAD_STATE`` of row ``row`` (modulo the batch; every row: None) becomes ``value``. ``seen``: observe reads
    that state too (its output then turns non-finite with it)."""

    n_x, n_u, n_y, dt = 8, 1, 2, 1.0

    def __init__(self, bad_k=None, row=None, value=np.nan, seen=False):
        self.bad_k, self.row, self.value, self.seen = bad_k, row, value, seen
        self.B = np.linspace(1.0, 0.3, self.n_x)

    def initial_state(self):
        return np.ones(self.n_x)

    def step(self, x, u, k):
        out = 0.9 * x + u[:, :1] * self.B
        if k == self.bad_k:
            out[slice(None) if self.row is None else self.row % x.shape[0], BAD_STATE] = self.value
        return out

    def observe(self, x):
        y = x[:, :2].copy()
        if self.seen:
            y[:, 1] += x[:, BAD_STATE]
        return y


def _checked(inner, label="poisoned"):
    """A checked model past its first step (which is repeated to test determinism, the repeat
    tested whole): the calls below are the ones that leave the test to their caller."""
    model = CheckedModel(inner, label)
    model.step(np.ones((1, 8)), np.zeros((1, 1)), 0)
    return model


def _message(model, x, u, k):
    """What the model's own test says of this call."""
    with pytest.raises(NumericalError) as err:
        model.step(x, u, k)
    return str(err.value)


def test_the_deferred_test_raises_the_steps_own_error():
    model = _checked(Poisoned(bad_k=3))
    x, u = np.ones((4, 8)), np.zeros((4, 1))
    expected = _message(_checked(Poisoned(bad_k=3)), x, u, 3)
    assert "step(x, u, k=3) returned non-finite values at k=3" in expected
    out = model.step(x, u, 3, finite_later=True)        # no error yet: the test is the caller's
    assert np.isnan(out[:, BAD_STATE]).all()
    with pytest.raises(NumericalError) as err:
        model.confirm_finite(out)                        # no proof: the test itself
    assert str(err.value) == expected


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_a_proof_that_fails_calls_for_the_test(value):
    model = _checked(Poisoned(bad_k=2, value=value))
    x, u = np.ones((3, 8)), np.zeros((3, 1))
    out = model.step(x, u, 2, finite_later=True)
    proof = out.sum(axis=1)                              # a sum over elements shows the bad one
    assert not np.isfinite(proof).all()
    with pytest.raises(NumericalError, match=r"step\(x, u, k=2\) returned non-finite values at k=2"):
        model.confirm_finite(out, proof)


def test_a_proof_that_holds_is_taken_and_a_false_one_is_tested():
    model = _checked(Poisoned(), "fine")
    x, u = np.ones((3, 8)), np.zeros((3, 1))
    out = model.step(x, u, 1, finite_later=True)
    model.confirm_finite(out, [out.sum(axis=1), out.sum(axis=0)])
    out = model.step(x, u, 2, finite_later=True)
    model.confirm_finite(out, False)                     # the pass could not tell: tested, finite
    # a proof is taken at its word (True: the caller's pass tested every element), False is not
    bad = _checked(Poisoned(bad_k=2), "bad")
    out = bad.step(x, u, 2, finite_later=True)
    bad.confirm_finite(out, True)
    out = bad.step(x, u, 2, finite_later=True)
    with pytest.raises(NumericalError, match=r"step\(x, u, k=2\) returned non-finite values at k=2"):
        bad.confirm_finite(out, False)
    out = bad.step(x, u, 2, finite_later=True)
    with pytest.raises(NumericalError, match="non-finite"):
        bad.confirm_finite(out, [np.zeros(3), np.array([0.0, np.nan])])     # one of the reductions fails
    # an overflowed sum of finite values is no proof of anything wrong
    big = _checked(Poisoned(bad_k=1, value=1e300), "big")
    out = big.step(x, u, 1, finite_later=True)
    big.confirm_finite(out, np.array([np.inf]))


def test_confirm_finite_names_a_misuse():
    model = _checked(Poisoned(), "fine")
    x, u = np.ones((2, 8)), np.zeros((2, 1))
    model.step(x, u, 0, finite_later=True)
    with pytest.raises(RuntimeError, match="not the result of the last step"):
        model.confirm_finite(np.ones((2, 8)))
    out = model.step(x, u, 1)                            # a checked step leaves nothing to confirm
    with pytest.raises(RuntimeError, match="not the result of the last step"):
        model.confirm_finite(out)


def test_observe_of_an_unconfirmed_non_finite_state_is_the_steps_error():
    """observe is given the step's result before the caller's pass (optimize): its own failure on
    a non-finite state is reported as the step's, as if the step had been tested first."""
    x, u = np.ones((2, 8)), np.zeros((2, 1))
    expected = _message(_checked(Poisoned(bad_k=4, seen=True), "p"), x, u, 4)
    model = _checked(Poisoned(bad_k=4, seen=True), "p")
    out = model.step(x, u, 4, finite_later=True)
    with pytest.raises(NumericalError) as err:
        model.observe(out)
    assert str(err.value) == expected


def test_observe_of_a_finite_state_keeps_its_own_error():
    class BadObserve(Poisoned):
        def observe(self, x):
            raise ValueError("sensor offline")

    model = _checked(BadObserve(), "p")
    x, u = np.ones((2, 8)), np.zeros((2, 1))
    out = model.step(x, u, 0, finite_later=True)
    with pytest.raises(ModelError, match="sensor offline"):
        model.observe(out)


# -- the three callers: the step's error, at the poisoned step --------------------------------

def _evaluate(model, runs=6):
    x = np.ones((N + 1, 8))
    u = np.zeros((N, 1))
    y = x[:, :2].copy()
    cost = TaskCost.build(target=np.ones(8), N=N, dt=1.0, hold_start=0.0, transient_weight=1.0, hold_weight=1.0,
                          control_weight=0.1, covariance_weight=0.0, band=None, u_lower=None, u_upper=None)
    return simulate_arrays(model, OpenLoop(1), x, u, y, cost, runs, 0, np.zeros(8), np.array([[0.1]]),
                           0.01 * np.eye(2), batch=runs)


@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_evaluate_names_the_run_and_step_of_a_non_finite_state(value):
    """(test_divergence: which run is named when only some diverge.)"""
    model = CheckedModel(Poisoned(bad_k=5, value=value), "poisoned")
    with pytest.raises(NumericalError) as err:
        _evaluate(model)
    text = str(err.value)
    assert text.startswith("run 0 (of runs 0-5) at step k = 6")
    assert "step(x, u, k=5) returned non-finite values at k=5" in text


def test_evaluate_of_a_finite_model_is_unchanged_by_the_deferred_test():
    """The same statistics as with the model's own test (a model without confirm_finite is
    stepped as always)."""
    class Unchecked:
        def __init__(self, inner):
            self.inner = inner
            for name in ("n_x", "n_u", "n_y", "dt"):
                setattr(self, name, getattr(inner, name))

        def step(self, x, u, k, w=None):
            return self.inner.step(x, u, k)

        def observe(self, x):
            return self.inner.observe(x)

    a = _evaluate(CheckedModel(Poisoned(), "fine"))
    b = _evaluate(Unchecked(CheckedModel(Poisoned(), "fine")))
    for name in ("cost", "error_mean", "error_std", "first_run_error", "cost_parts"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def _propagate(model, m=5, C=2):
    noise = draw_noise(np.random.default_rng(0), m, N, np.full(8, 0.1), np.array([[0.1]]), 0.01 * np.eye(2))
    U = np.zeros((C, N, 1))
    return propagate(model, U, np.ones(8), noise, lambda k, mu, tr: np.zeros(mu.shape[0]),
                     lambda u: np.zeros(u.shape[0]), keep_first=True)


def test_optimize_of_a_finite_model_gives_the_same_belief():
    a = _propagate(CheckedModel(Poisoned(), "fine"))
    b = _propagate(Poisoned())
    np.testing.assert_array_equal(a.mean, b.mean)
    np.testing.assert_array_equal(a.std, b.std)
    np.testing.assert_array_equal(a.cost, b.cost)


def _identify(model):
    u = np.zeros((N, 1))
    return impulse_experiments(model, np.ones(8), u, 0.01, N, max_rollouts=4)


# optimize: rows of (C=2) x (m + 1 = 6), 5 and 11 the nominals; identify: row 0 the chunk's reference
@pytest.mark.parametrize("run, bad_k, row", [(_propagate, 3, r) for r in (None, 2, 5, 11)]
                         + [(_identify, 5, r) for r in (None, 0, 2)])
def test_optimize_and_identify_name_the_step_of_a_non_finite_state(run, bad_k, row):
    model = CheckedModel(Poisoned(bad_k=bad_k, row=row), "poisoned")
    with pytest.raises(NumericalError, match=rf"step\(x, u, k={bad_k}\) returned non-finite values at k={bad_k}"):
        run(model)


def test_identify_of_a_finite_model_gives_the_same_markov_parameters():
    a = _identify(CheckedModel(Poisoned(), "fine"))
    b = _identify(Poisoned())
    np.testing.assert_array_equal(a.markov, b.markov)
