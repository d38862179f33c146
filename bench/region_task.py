"""The region task (issue 19, target 2): ROM-LQG designed for the region against the design for
the whole field, both scored on the region's task.

    python bench/region_task.py RUN_DIR [--config configs/heat2d_region.yaml]

RUN_DIR holds a finished ``soc run`` of the config (nominal.h5, rom.h5 with POD outputs). The
script designs the LQR twice on that ROM, the same Kalman gains: with the region's weight
carried to the POD coordinates (``G = U' diag(q) U``, what ``soc design`` does) and with the
uniform weight of the whole field (``G = I``); then runs both through the same Monte Carlo (same
seed, same noise) on the region's cost and success metric, and prints the table.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from soc_cli.numerics.control.controllers import LQGController
from soc_cli.numerics.control.lqg import lqr_gains
from soc_cli.numerics.control.weights import pod_state_weight, rom_state_weights
from soc_cli.numerics.simulation.montecarlo import simulate
from soc_cli.stages.linear import noise_of

sys.path.insert(0, str(Path(__file__).resolve().parent))
from finished_run import arguments, read_run  # noqa: E402  (bench/finished_run.py)


def main() -> None:
    args = arguments(__doc__, "configs/heat2d_region.yaml", None)
    r = read_run(args)
    cfg, model, problem, nom, rom, designed, plan = r.cfg, r.model, r.problem, r.nominal, r.rom, r.gains, r.plan
    cost = problem.cost
    rows, costs = {}, []
    for label, G in (("designed for the region", pod_state_weight(rom.pod_basis, cost.state_weight)),
                     ("designed for the whole field", None)):
        Q = rom_state_weights(rom.C, problem.Q_y, problem.Q_f, cost.weights, cfg.design.weight_schedule,
                              rom.C_z, model.n_x, G)
        L, _ = lqr_gains(rom.A, rom.B, Q[:-1], problem.R, Q[-1])
        st = simulate(model, LQGController(rom.A, rom.B, rom.C, L, designed.K), nom, cost, noise_of(problem), plan)
        rows[label] = {"region_cost": float(st.cost.mean()),
                       "region_cost_se": float(st.cost.std(ddof=1) / np.sqrt(st.cost.size)),
                       "in_band_fraction": float(st.in_band.mean())}
        costs.append(st.cost)
    d = costs[1] - costs[0]     # paired: the same runs' noise
    rows["whole field minus region (paired)"] = {"mean": float(d.mean()),
                                                 "se": float(d.std(ddof=1) / np.sqrt(d.size))}
    print(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
