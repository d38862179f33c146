"""The rate weight (issue 19): ROM-LQG designed with the task's rate weight (the state augmented
with the move applied last, numerics/control/rate.py) against the same LQR that ignores it, both
scored on the task with the rate term.

    python bench/rate_task.py RUN_DIR [--config configs/heat1d_rate.yaml] [--runs 1000]

RUN_DIR holds a finished ``soc run`` of the config. The script designs the LQR twice on that ROM
with the design's own weights (gains.h5's Q) and the same Kalman gains, runs both through the
same Monte Carlo (same seed, same noise) and prints, per design: the expected cost (± s.e.), its
rate term, and the mean |u_k - u_{k-1}| of the applied commands (k >= 1, over inputs and runs);
then the paired cost difference.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from soc_cli.numerics.control.controllers import LQGController
from soc_cli.numerics.control.lqg import lqr_gains
from soc_cli.numerics.control.rate import rate_lqr_gains
from soc_cli.numerics.simulation.montecarlo import simulate
from soc_cli.stages.linear import noise_of

sys.path.insert(0, str(Path(__file__).resolve().parent))
from finished_run import arguments, read_run  # noqa: E402  (bench/finished_run.py)


class Recording:
    """A controller that sums the applied moves' |u_k - u_{k-1}| and their rate cost."""

    def __init__(self, inner: LQGController, u_nom: np.ndarray, R_d: np.ndarray) -> None:
        self.inner, self.u_nom, self.R_d = inner, u_nom, R_d
        self.abs_sum = self.rate_sum = 0.0
        self.count = 0
        self.prev = None

    def reset(self, runs: int) -> None:
        self.inner.reset(runs)
        self.prev = None

    def control(self, k: int) -> np.ndarray:
        return self.inner.control(k)

    def update(self, k: int, du: np.ndarray, dy_next: np.ndarray) -> None:
        u = self.u_nom[k] + du
        if k >= 1:
            d = u - self.prev
            self.abs_sum += float(np.abs(d).sum())
            self.count += d.size
            self.rate_sum += float(np.einsum("bi,ij,bj->", d, self.R_d, d))
        self.prev = u
        self.inner.update(k, du, dy_next)


def main() -> None:
    args = arguments(__doc__, "configs/heat1d_rate.yaml", None)
    r = read_run(args)
    model, problem, nom, rom, designed, plan = r.model, r.problem, r.nominal, r.rom, r.gains, r.plan
    cost = problem.cost
    if cost.rate_weight is None:
        raise SystemExit(f"{args.config}: the task has no cost.rate_weight")
    Q = designed.Q
    R = designed.R if designed.R is not None else problem.R
    runs = plan.runs
    rows, costs = {}, []
    for label in ("rate-aware design", "design ignoring the rate weight"):
        if label.startswith("rate-aware"):
            L, L_u, _, _ = rate_lqr_gains(rom.A, rom.B, Q[:-1], R, Q[-1], designed.M, cost.rate_weight)
        else:
            (L, _), L_u = lqr_gains(rom.A, rom.B, Q[:-1], R, Q[-1], designed.M), None
        ctrl = Recording(LQGController(rom.A, rom.B, rom.C, L, designed.K, L_u), nom.u, cost.rate_weight)
        st = simulate(model, ctrl, nom, cost, noise_of(problem), plan)
        rows[label] = {"expected_cost": float(st.cost.mean()),
                       "expected_cost_se": float(st.cost.std(ddof=1) / np.sqrt(st.cost.size)),
                       "rate_term_mean": ctrl.rate_sum / runs,
                       "mean_abs_du": ctrl.abs_sum / max(ctrl.count, 1),
                       "in_band_fraction": float(st.in_band.mean()) if st.in_band is not None else None}
        costs.append(st.cost)
    d = costs[1] - costs[0]     # paired: the same runs' noise
    rows["ignoring minus rate-aware (paired)"] = {"mean": float(d.mean()),
                                                  "se": float(d.std(ddof=1) / np.sqrt(d.size))}
    print(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
