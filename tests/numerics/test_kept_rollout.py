"""The optimum's rollout kept from the optimizer's own residuals (BeliefProblem.kept).

The truth is the propagation the stage would otherwise run, ``enkf.propagate(..., keep_first=
True)`` with the task's costs: the kept rollout must be its bits, and a stage that keeps it must
write the nominal the stage that does not keep it writes.
"""

import h5py
import numpy as np
import pytest

from soc_cli import load_config
from soc_cli.numerics.planning import belief as belief_module
from soc_cli.numerics.planning import enkf
from soc_cli.numerics.planning.belief import belief_input_cost, belief_state_cost
from soc_cli.numerics.planning.optimize import KnotBasis, NominalObjective, nominal_gauss_newton
from soc_cli.stages import optimize as optimize_stage
from tests.numerics.test_nominal_gn import N, SPACING, linear_problem
from tests.tiny import tiny_config


def chain_problem(remember=True):
    _, belief = linear_problem(remember=remember)      # a linear chain, its task and noise
    return belief.model, belief


def propagated(belief, U):
    cost = belief.cost
    return enkf.propagate(belief.model, U[None], belief.x0, belief.noise, belief_state_cost(cost, belief.x0.size),
                          cost.control_term, keep_first=True, input_cost=belief_input_cost(cost, belief.model, U[None]))


def same_bits(a, b):
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def test_the_optimum_kept_is_the_final_propagations_bits():
    model, belief = chain_problem()
    basis = KnotBasis(N, SPACING)
    obj = NominalObjective(belief, basis, 1e-3)
    z0 = np.zeros((basis.knots.size, 2))
    result = nominal_gauss_newton(obj, z0, 1e-10, 20)
    assert result.iterations >= 2            # trials accepted (and refused) before the end
    U = obj.controls(result.z)
    kept = belief.kept(U)
    truth = propagated(belief, U)
    assert kept is not None
    for name in ("cost", "mean", "std", "x"):
        assert same_bits(getattr(kept, name), getattr(truth, name)), name
    assert kept.model_steps == truth.model_steps
    assert belief.kept(U) is None            # handed over once, then let go


def test_a_control_that_was_not_run_is_not_kept():
    model, belief = chain_problem()
    basis = KnotBasis(N, SPACING)
    obj = NominalObjective(belief, basis, 1e-3)
    z = np.random.default_rng(1).uniform(-1, 1, (basis.knots.size, 2))
    obj.residual(z)
    other = obj.controls(z).copy()
    other[3, 1] = np.nextafter(other[3, 1], np.inf)      # one ulp away
    assert belief.kept(other) is None


@pytest.mark.parametrize("why", ["stochastic model", "too big"])
def test_nothing_is_kept_for_a_stochastic_or_large_belief(monkeypatch, why):
    model, belief = chain_problem(remember=why != "stochastic model")
    if why == "too big":
        monkeypatch.setattr(belief_module, "KEEP_BYTES", 3 * (N + 1) * 6 * 8 - 1)
    basis = KnotBasis(N, SPACING)
    obj = NominalObjective(belief, basis, 1e-3)
    z = np.random.default_rng(2).uniform(-1, 1, (basis.knots.size, 2))
    obj.residual(z)
    assert belief.kept(obj.controls(z)) is None


def test_the_best_of_several_residuals_is_kept_with_the_latest():
    """The lowest cost so far and the latest call: an optimizer ends on its best accepted point,
    and a refused trial after it must not push that point out."""
    model, belief = chain_problem()
    basis = KnotBasis(N, SPACING)
    obj = NominalObjective(belief, basis, 1e-3)
    rng = np.random.default_rng(3)
    zs = [rng.uniform(-1, 1, (basis.knots.size, 2)) for _ in range(3)]
    costs = [float(obj.residual(z) @ obj.residual(z)) for z in zs]
    best = int(np.argmin(costs))
    for z in zs:
        obj.residual(z)
    later = rng.uniform(-5, 5, (basis.knots.size, 2))      # worse than the best, evaluated last
    obj.residual(later)
    kept = belief.kept(obj.controls(zs[best]))
    assert kept is not None and same_bits(kept.x, propagated(belief, obj.controls(zs[best])).x)


def test_the_stage_writes_the_same_nominal_with_fewer_model_steps(tmp_path, monkeypatch):
    """optimize with the kept rollout against optimize with the final propagation (KEEP_BYTES 0):
    every dataset bit for bit; the model steps differ by the final propagation's N (m + 1)."""
    import yaml

    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(tiny_config(optimize={"method": "gauss_newton_nominal", "max_iter": 4,
                                                         "ensemble_size": 6, "seed": 0})))
    cfg = load_config(path)
    runs = {}
    for name, limit in (("kept", belief_module.KEEP_BYTES), ("propagated", 0)):
        monkeypatch.setattr(belief_module, "KEEP_BYTES", limit)
        result = optimize_stage.run(cfg, tmp_path / name)
        with h5py.File(result.path, "r") as f:
            names = []
            f.visititems(lambda k, v: names.append(k) if isinstance(v, h5py.Dataset) else None)
            runs[name] = ({k: f[k][()] for k in names}, int(f.attrs["model_steps"]))
    (kept, kept_steps), (prop, prop_steps) = runs["kept"], runs["propagated"]
    assert kept.keys() == prop.keys() and "belief_std" in kept
    for k in kept:
        assert same_bits(np.asarray(kept[k]), np.asarray(prop[k])), k
    steps = cfg.horizon.steps
    assert prop_steps - kept_steps == steps * (cfg.optimize.ensemble_size + 1)


def test_a_non_finite_cost_never_displaces_the_best():
    """The best is kept by its cost: a later NaN (a diverged trial) leaves it, a later lower cost
    takes its place, and a best whose cost is not finite gives way to any."""
    _, belief = chain_problem()
    U = [np.full((N, 2), float(i)) for i in range(4)]

    def rollout(cost):
        return enkf.BeliefRollout(np.array([cost]), 1, x=np.full((N + 1, 6), cost))

    belief._keep(U[0], rollout(5.0))
    belief._keep(U[1], rollout(np.nan))
    belief._keep(U[2], rollout(7.0))
    assert belief.kept(U[0]) is not None          # the best survived the NaN and a worse one
    belief._keep(U[1], rollout(np.nan))
    belief._keep(U[3], rollout(9.0))
    belief._keep(U[2], rollout(np.nan))           # the latest: not the one looked for
    assert belief.kept(U[3]) is not None          # a NaN best gave way to 9.0, and a NaN did not take it back
