"""Disturbances not at the actuators (issue 19, target 4): the ROM-LQG against the full-order
oracle and against designs that pretend the noise enters at the inputs.

``python bench/disturbance.py [CONFIG] [--run-dir DIR] [--runs N]`` runs ``soc run`` on CONFIG
(default ``configs/heat1d_disturbance.yaml``, a heat1d with ``disturbance_channels``), then
simulates, on the same noise (the same seed: a paired comparison), the ROM-LQG whose Kalman
filter pretends the process noise enters at the heaters, ``B (c I) B'`` instead of
``B_w W B_w'``, for a few ``c``: ``c_match`` gives the same total process-noise energy on the ROM
(``sum_k tr(B_k c I B_k') = sum_k tr(B_w,k W B_w,k')``), and ``c_match`` times 0.1, 0.3, 3 and 10.
The LQR gains are the design's own. Prints each controller's expected cost with its standard
error, and the paired difference to the ROM-LQG with its standard error.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from soc_cli import load_artifact, load_config, run_pipeline  # noqa: E402
from soc_cli.models import build_model  # noqa: E402
from soc_cli.numerics.control.controllers import LQGController  # noqa: E402
from soc_cli.numerics.control.lqg import kalman_gains  # noqa: E402
from soc_cli.numerics.linear import Nominal  # noqa: E402
from soc_cli.numerics.simulation.montecarlo import RunPlan, simulate  # noqa: E402
from soc_cli.stages.evaluate import saturation_bounds  # noqa: E402
from soc_cli.stages.linear import noise_of  # noqa: E402
from soc_cli.stages.problem import build_problem  # noqa: E402

FACTORS = (0.1, 0.3, 1.0, 3.0, 10.0)


def compare(config: str | Path, run_dir: str | Path, runs: int | None = None, factors=FACTORS) -> dict:
    """Run the pipeline and the pretend designs; the figures as a dict (see the module docstring)."""
    cfg = load_config(config)
    if runs is not None:
        cfg = cfg.with_overrides({"evaluate.runs": runs})
    run_pipeline(cfg, run_dir, force=True)
    run_dir = Path(run_dir)
    model = build_model(cfg.model, base_dir=cfg.base_dir)
    problem = build_problem(cfg, model)
    noise = noise_of(problem)
    nom, rom, gains = (load_artifact(run_dir / f) for f in ("nominal.h5", "rom.h5", "gains.h5"))
    evaluation = load_artifact(run_dir / "evaluation.h5")
    nominal = Nominal(u=np.asarray(nom["u"]), y=np.asarray(nom["y"]), x=np.asarray(nom["x"]))
    A, B, C, B_w = (np.asarray(rom[k]) for k in ("A", "B", "C", "B_w"))
    r = A.shape[1]
    L, P = np.asarray(gains["L"]), np.asarray(gains["P"])
    energy_w = float(sum(np.trace(B_w[k] @ problem.W @ B_w[k].T) for k in range(A.shape[0])))
    energy_u = float(sum(np.trace(B[k] @ B[k].T) for k in range(A.shape[0])))
    c_match = energy_w / energy_u
    plan = RunPlan(cfg.evaluate.runs, cfg.evaluate.seed, 1000, saturation_bounds(cfg, problem))
    base = np.asarray(evaluation["closed_loop"]["cost"])
    rows = {"closed_loop": _row(base, base), "oracle": _row(np.asarray(evaluation["oracle"]["cost"]), base)}
    for f in factors:
        W_u = f * c_match * np.eye(model.n_u)
        K, _ = kalman_gains(A, B, C, W_u, problem.V, P[0])
        st = simulate(model, LQGController(A, B, C, L, K), nominal, problem.cost, noise, plan)
        rows[f"pretend_inputs_x{f:g}"] = _row(st.cost, base)
    return {"config": str(config), "runs": int(cfg.evaluate.runs), "rom_order": int(r), "c_match": c_match,
            "controllers": rows}


def _row(cost: np.ndarray, base: np.ndarray) -> dict:
    n = cost.size
    d = cost - base
    return {"expected_cost": float(cost.mean()), "se": float(cost.std(ddof=1) / np.sqrt(n)),
            "minus_closed_loop": float(d.mean()), "minus_closed_loop_se": float(d.std(ddof=1) / np.sqrt(n)),
            "ratio_to_closed_loop": float(cost.mean() / base.mean())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config", nargs="?", default=str(ROOT / "configs" / "heat1d_disturbance.yaml"))
    ap.add_argument("--run-dir", default=str(ROOT / "runs" / "bench_disturbance"))
    ap.add_argument("--runs", type=int, default=None)
    args = ap.parse_args()
    out = compare(args.config, args.run_dir, args.runs)
    print(f"{out['config']}: {out['runs']} runs, ROM order {out['rom_order']}, c_match {out['c_match']:.4g}")
    print(f"{'controller':<24} {'expected cost':>14} {'se':>8} {'- closed_loop':>14} {'se':>8} {'ratio':>8}")
    for name, row in out["controllers"].items():
        print(f"{name:<24} {row['expected_cost']:>14.5g} {row['se']:>8.3g} {row['minus_closed_loop']:>14.4g} "
              f"{row['minus_closed_loop_se']:>8.3g} {row['ratio_to_closed_loop']:>8.5f}")
    path = ROOT / "runs" / "bench_disturbance.json"
    path.parent.mkdir(exist_ok=True)
    path.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
