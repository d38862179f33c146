"""Replanning on the general task (issue 19): the replan controller charging the task's own terms
(a region's or per-state weight, a control matrix or reference, a rate weight) against the same
controller charging the uniform task it used before (``ReplanController.task = None``: every
state alike, ``control_weight ||u||^2``, no rate term; the line search always charged the true
cost), the same with only its re-solve uniform (the trigger's scale the task's), and ROM-LQG, on
the same noise.

    python bench/replan_task.py RUN_DIR --config CONFIG [--runs 200]

RUN_DIR holds a finished ``soc run`` of CONFIG (with POD performance outputs). Prints per
controller the expected cost (± s.e.), replans per run and the replanning's seconds.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from soc_cli.numerics.control.controllers import LQGController
from soc_cli.numerics.control.replan import ReplanController, ReplanOptions
from soc_cli.numerics.simulation.montecarlo import simulate
from soc_cli.stages.linear import noise_of

sys.path.insert(0, str(Path(__file__).resolve().parent))
from finished_run import arguments, read_run  # noqa: E402  (bench/finished_run.py)


def main() -> None:
    args = arguments(__doc__, None, 200)
    r = read_run(args)
    cfg, model, problem, nom, rom, gains, plan = r.cfg, r.model, r.problem, r.nominal, r.rom, r.gains, r.plan
    bounds = plan.bounds
    o = cfg.evaluate.replan
    options = ReplanOptions(trigger=o.trigger, threshold=o.threshold, max_replans=o.max_replans, min_gap=o.min_gap,
                            block=o.block, iterations=o.iterations)
    rows, costs = {}, {}
    for label in ("ROM-LQG", "replan on the task", "replan re-solving the uniform task, the task's trigger scale",
                  "replan on the uniform task (before)"):
        if label == "ROM-LQG":
            ctrl = LQGController(rom.A, rom.B, rom.C, gains.L, gains.K, gains.L_u)
        else:
            ctrl = ReplanController(model, nom, rom, gains, noise_of(problem), problem.cost, bounds, options)
            if "uniform" in label:  # the re-solve's gradient and Gauss-Newton matrix of the uniform task
                ctrl.task = None
            if "before" in label:   # the code before: the trigger's scale of the uniform task too
                cost, x_nom, u_nom = problem.cost, nom.states, nom.u
                state = cost.weights[1:] * np.mean((x_nom[1:] - cost.target) ** 2, axis=1)
                control = cost.control_weight * np.sum(u_nom ** 2, axis=1)
                ctrl.rest_nominal[:-1] = np.cumsum((state + control)[::-1])[::-1]
        t0 = time.perf_counter()
        st = simulate(model, ctrl, nom, problem.cost, noise_of(problem), plan)
        rows[label] = {"expected_cost": float(st.cost.mean()),
                       "expected_cost_se": float(st.cost.std(ddof=1) / np.sqrt(st.cost.size)),
                       "in_band_fraction": None if st.in_band is None else float(st.in_band.mean()),
                       "replans_mean": st.extras.get("replans", 0) / args.runs,
                       "seconds": time.perf_counter() - t0}
        costs[label] = st.cost
    d = costs["replan on the uniform task (before)"] - costs["replan on the task"]
    rows["before minus on the task (paired)"] = {"mean": float(d.mean()), "se": float(d.std(ddof=1) / np.sqrt(d.size))}
    print(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
