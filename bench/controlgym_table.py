"""controlgym's benchmark systems: the exact TV-LQG against controlgym's own LQG (issue 19, target 1).

For each environment, the mean H2 cost (minus the environment's total reward over its n_steps
stages) of

- (a) the exact finite-horizon time-varying LQG on the true matrices with the initial state
  unknown (mean ``init_state``, covariance ``random_init_state_cov I``), the filter seeing y_k
  before u_k, the environment's noise statistics (w ~ N(0, noise_cov I) driving the state through
  B1 and the sensors through D21, correlated), the sensor-noise floor where D21 D21' is singular
  and the stabilizing terminal weight where the task is degenerate
  (:mod:`soc_cli.numerics.control.exact_lqg`): Monte Carlo over ``--runs`` runs and the analytic
  expected cost; also (a') the same with the sensor noise drawn independently of the disturbance
  (what ``default_noise()``'s three keys state when the framework draws w and v apart);
- (b) controlgym's ``controllers.LQG`` (steady-state gains, its own filter) started at the true
  initial state, as its ``run`` does, and (c) started at the mean ``init_state``: ``--seeds``
  seeds each, the environment's own ``step`` and noise. Costs sum all n_steps stages (controlgym's
  ``run`` leaves out the last stage's reward; the difference is one stage in n_steps).

- (d) with ``--soc``: soc's whole pipeline (``soc run`` on configs/controlgym_he1.yaml with
  ``model.params.env`` set, ``cost: {}``, ``noise: {}``, ``--runs`` Monte Carlo runs): the
  ROM-LQG's and the oracle's Monte Carlo mean, and the ROM-LQG loop's exact expected cost on the
  true system (closed-loop second moments: no sampling error), against the exact TV-LQG of the
  same problem (soc's noise keys draw the sensor noise apart from the disturbance: (a')).

Every figure with its standard error. Prints Markdown tables and writes JSON
(``runs/controlgym_table.json``). About 10 minutes for the twelve environments (controlgym's
environment draws each step's noise with ``multivariate_normal``: ~0.5 s per 1000-step run).

Usage: python bench/controlgym_table.py [--envs he1,he2] [--runs 200] [--seeds 40] [--steps N] [--soc]
       [--config FILE] [--run-root DIR] [--out FILE]      (make bench-controlgym: all of it, ~25 min)
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from soc_cli.models.controlgym import import_controller_module, import_envs, make_controlgym
from soc_cli.numerics.control.exact_lqg import (LQGSystem, exact_lqg, measurement_floor, simulate_exact_lqg,
                                                stabilizing_terminal_weight)

ENVS = ["he1", "he2", "he4", "ac4", "ac6", "dis1", "psm", "toy", "cm1", "lah", "umv", "bdt1"]

# issue 19's table (controlgym 40 seeds, exact LQG 200 runs): true x0, from the mean, exact
ISSUE = {"he1": (1.025, 36.47, 2.97), "he2": (248.8, 3719, 251.4), "he4": (49.28, 1627, 59.6),
         "ac4": (2.313, 2.615, 0.370), "ac6": (288.0, 313.0, 279.7), "dis1": (89.48, 97.39, 81.7),
         "psm": (53.40, 53.98, 25.6), "toy": (26.12, 26.40, 25.7), "cm1": (42.99, 46.82, 29.8),
         "lah": (191.7, 191.7, 179.5), "umv": (3425, 3425, 0.0), "bdt1": (122.0, 119.1, 106.1)}


def _env(env_id: str, n_steps: int | None):
    envs = import_envs()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        return envs.LinearControlEnv(id=env_id, **({} if n_steps is None else {"n_steps": n_steps}))


def problem_of(env_id: str, correlated: bool = True) -> tuple[dict, object, float]:
    """The exact LQG's arguments for the environment's problem, the terminal-weight finding, the floor."""
    inner = make_controlgym(env_id)
    Sigma_w = inner.noise_cov * np.eye(inner.n_w)
    Sigma0 = inner.random_init_state_cov * np.eye(inner.n_x)
    G, H = inner.B1, inner.D21
    delta = measurement_floor(inner.C, G, H, Sigma_w, Sigma0)
    if not correlated:  # the sensors' share of w drawn independently of the disturbance
        G = np.hstack([G, np.zeros_like(G)])
        H = np.hstack([np.zeros_like(H), H])
        Sigma_w = inner.noise_cov * np.eye(2 * inner.n_w)
    p = dict(A=inner._A, B=inner._B, C=inner.C, Q=inner.Q, R=inner.R, S=inner.S, G=G, H=H, Sigma_w=Sigma_w,
             Sigma_v=delta * np.eye(inner.n_y), m0=inner.initial_state(), Sigma0=Sigma0)
    tw = stabilizing_terminal_weight(p["A"], p["B"], p["Q"], p["R"], p["S"])
    return p, tw, delta


def exact_tvlqg(env_id: str, runs: int, N: int, seed: int = 0, correlated: bool = True,
                observe_first: bool = True) -> dict:
    """(a): Monte Carlo mean and SE of the H2 cost (``runs`` > 0), and the analytic expected stage
    cost; ``observe_first=False``: without y_0 (soc's information pattern)."""
    p, tw, delta = problem_of(env_id, correlated)
    sol = exact_lqg(LQGSystem(**{**p, "R": tw.R}), N=N, Q_N=tw.Q_N, observe_first=observe_first)
    if not runs:
        return {"analytic": sol.stage_cost, "degenerate": tw.degenerate, "reason": tw.reason,
                "measurement_floor": delta}
    cost, _, _ = simulate_exact_lqg(sol, LQGSystem(**p), runs=runs, rng=np.random.default_rng(seed), Q_N=tw.Q_N)
    return {"mean": float(cost.mean()), "se": float(cost.std(ddof=1) / np.sqrt(runs)), "runs": runs,
            "analytic": sol.stage_cost, "degenerate": tw.degenerate, "reason": tw.reason, "measurement_floor": delta}


def soc_pipeline(env_id: str, config: Path, run_root: Path, runs: int | None = None, steps: int | None = None) -> dict:
    """(d): soc's whole pipeline (``soc run``) from the black box, ``cost: {}`` and ``noise: {}``.

    The shipped config with ``model.params.env`` set to ``env_id`` (and ``evaluate.runs``,
    ``horizon.steps`` where given), run in ``run_root/env_id``. Returns each controller's Monte
    Carlo mean and standard error (summary.json), the ROM-LQG loop's exact expected cost on the
    true system (:func:`~soc_cli.numerics.control.exact_lqg.loop_cost` of rom.h5's ROM and
    gains.h5's gains: the same problem, sensor noise drawn apart, y_0 unused), the oracle's (the
    exact TV-LQG without y_0, which the oracle is: tests/stages/test_benchmark_oracle.py), the
    stages' times and the ROM's facts.
    """
    import yaml

    from soc_cli import build_model, load_artifact, load_config
    from soc_cli.numerics.control.exact_lqg import LinearLoop, loop_cost
    from soc_cli.stages.linear import gains_from, rom_from
    from soc_cli.stages.problem import build_problem

    data = yaml.safe_load(Path(config).read_text())
    data["model"]["params"]["env"] = env_id
    if runs is not None:
        data["evaluate"]["runs"] = runs
    if steps is not None:
        data["horizon"]["steps"] = steps
    run = Path(run_root) / env_id
    run.mkdir(parents=True, exist_ok=True)
    cfg_path = run.parent / f"{env_id}.yaml"
    cfg_path.write_text(yaml.safe_dump(data, sort_keys=False))
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "soc_cli", "run", "--config", str(cfg_path), "--run-dir", str(run),
                           "--force", "--quiet"], capture_output=True, text=True)
    code = done.returncode
    wall = time.perf_counter() - t0
    out: dict = {"seconds": wall, "exit_code": code}
    if code or not (run / "summary.json").is_file():
        out["error"] = f"soc run exited {code}: {done.stderr.strip()[-400:]}"
        return out
    summary = json.loads((run / "summary.json").read_text())
    n_runs = summary["runs"]
    for name, row in summary["controllers"].items():
        out[name] = {"mean": row["expected_cost"], "se": row["cost_std"] / np.sqrt(n_runs)}
    out["timing_s"] = summary["timing_s"]
    cfg = load_config(cfg_path)
    model = build_model(cfg.model, base_dir=cfg.base_dir)
    problem = build_problem(cfg, model)
    rom_art, gains_art = load_artifact(run / "rom.h5"), load_artifact(run / "gains.h5")
    rom = rom_from(rom_art, problem)
    gains = gains_from(gains_art, rom)
    p, _, _ = problem_of(env_id, correlated=False)
    system = LQGSystem(**p)
    with np.errstate(all="ignore"):
        try:
            out["closed_loop_analytic"] = loop_cost(system, LinearLoop(rom.A, rom.B, rom.C, gains.L, gains.K)).stage_cost
        except Exception as err:  # an unbounded loop
            out["closed_loop_analytic"] = float("nan")
            out["closed_loop_analytic_error"] = str(err)
    out["rom_order"] = int(np.max(np.asarray(rom_art["order"])))
    out["markov_rel_error"] = float(rom_art.attrs["markov_rel_error"])
    out["degenerate_task"] = gains_art.attrs.get("degenerate_task")
    out["runs"] = n_runs
    return out


def controlgym_lqg(env_id: str, seeds: int, n_steps: int | None = None, from_mean: bool = False) -> dict:
    """(b)/(c): controlgym's own LQG on the environment's own noisy steps, one run per seed.

    Returns the per-seed costs over all stages and over the first n_steps - 1 (what ``LQG.run``
    sums).
    """
    lqg = import_controller_module("lqg")  # controlgym's own LQG, without torch
    env = _env(env_id, n_steps)
    controller = lqg.LQG(env)
    full, short = [], []
    for s in range(seeds):
        _, info = env.reset(seed=s)
        est = np.asarray(env.init_state, dtype=float).copy() if from_mean else info["state"]
        total = 0.0
        for t in range(env.n_steps):
            action = controller.select_action(est)
            observation, reward, terminated, truncated, info = env.step(action)
            if t == env.n_steps - 1:
                short.append(-total)
            total += reward
            if terminated or truncated:
                break
            est = controller.evolve_state_estimate(est, action, observation)
        full.append(-total)
    full = np.asarray(full)
    return {"mean": float(full.mean()), "se": float(full.std(ddof=1) / np.sqrt(seeds)), "seeds": seeds,
            "run_mean": float(np.mean(short)), "costs": full.tolist(), "costs_run": short}


def _fmt(m: float, se: float) -> str:
    digits = 4 if abs(m) < 1e4 else 5
    return f"{m:.{digits}g} ± {se:.2g}"


def _soc_table(rows: dict) -> None:
    """The soc columns: each controller's Monte Carlo mean and the ROM-LQG's exact expected cost
    against the exact TV-LQG of the same problem (sensor noise drawn apart, y_k before u_k)."""
    print()
    print("| env | exact TV-LQG, same problem (analytic) | soc ROM-LQG (MC) | ROM-LQG (analytic) | ROM-LQG / exact "
          "| oracle (MC) | controlgym LQG, from the mean | controlgym LQG, true x0 | ROM order | soc run (s) |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for env_id, r in rows.items():
        d = r.get("soc")
        if d is None:
            continue
        yard = r["exact_independent_noise"]["analytic"]
        b, c = r.get("controlgym_true_x0"), r.get("controlgym_from_mean")
        if "error" in d:
            print(f"| {env_id} | {yard:.4g} | {d['error']} | | | | | | | {d['seconds']:.0f} |")
            continue
        cl, orc, an = d["closed_loop"], d.get("oracle"), d["closed_loop_analytic"]
        print(f"| {env_id} | {yard:.4g} | {_fmt(cl['mean'], cl['se'])} | {an:.4g} | {an / yard:.4f} "
              f"| {_fmt(orc['mean'], orc['se']) if orc else ''} | {_fmt(c['mean'], c['se']) if c else ''} "
              f"| {_fmt(b['mean'], b['se']) if b else ''} | {d['rom_order']} | {d['seconds']:.0f} |")
    for env_id, r in rows.items():
        d = r.get("soc")
        if d and d.get("degenerate_task"):
            print(f"- {env_id}: {d['degenerate_task']}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", default=",".join(ENVS))
    ap.add_argument("--runs", type=int, default=200, help="Monte Carlo runs of the exact TV-LQG and of soc")
    ap.add_argument("--seeds", type=int, default=40, help="controlgym LQG seeds (0: skip controlgym's LQG)")
    ap.add_argument("--steps", type=int, default=None, help="horizon (default: the environment's n_steps)")
    ap.add_argument("--soc", action="store_true", help="also soc's pipeline (soc run) on --config")
    ap.add_argument("--config", default=str(Path(__file__).resolve().parents[1] / "configs" / "controlgym_he1.yaml"))
    ap.add_argument("--run-root", default="runs/controlgym_soc", help="soc's run directories, one per environment")
    ap.add_argument("--out", default="runs/controlgym_table.json")
    args = ap.parse_args(argv)
    rows = {}
    t_all = time.perf_counter()
    for env_id in args.envs.split(","):
        t0 = time.perf_counter()
        N = args.steps or _env(env_id, None).n_steps
        row = {"n_steps": N,
               "exact": exact_tvlqg(env_id, args.runs, N),
               "exact_independent_noise": exact_tvlqg(env_id, args.runs, N, correlated=False),
               "exact_independent_no_y0": exact_tvlqg(env_id, 0, N, correlated=False, observe_first=False)}
        if args.seeds:
            row["controlgym_true_x0"] = controlgym_lqg(env_id, args.seeds, args.steps)
            row["controlgym_from_mean"] = controlgym_lqg(env_id, args.seeds, args.steps, from_mean=True)
        if args.soc:
            row["soc"] = soc_pipeline(env_id, Path(args.config), Path(args.run_root), args.runs, args.steps)
        row["seconds"] = time.perf_counter() - t0
        rows[env_id] = row
        print(f"{env_id}: {row['seconds']:.1f} s", file=sys.stderr, flush=True)
    if args.seeds:
        print("| env | controlgym LQG, true x0 | controlgym LQG, from the mean | exact TV-LQG, x0 unknown (MC) "
              "| analytic | sensor noise drawn apart (MC / analytic) | issue: true x0 / mean / exact |")
        print("|---|---:|---:|---:|---:|---:|---|")
        for env_id, r in rows.items():
            a, ai, b, c = r["exact"], r["exact_independent_noise"], r["controlgym_true_x0"], r["controlgym_from_mean"]
            issue = ISSUE.get(env_id)
            print(f"| {env_id} | {_fmt(b['mean'], b['se'])} | {_fmt(c['mean'], c['se'])} | {_fmt(a['mean'], a['se'])} "
                  f"| {a['analytic']:.4g} | {_fmt(ai['mean'], ai['se'])} / {ai['analytic']:.4g} "
                  f"| {' / '.join(f'{v:g}' for v in issue) if issue else ''} |")
        for env_id, r in rows.items():
            if r["exact"]["degenerate"]:
                print(f"- {env_id}: {r['exact']['reason']}")
    if args.soc:
        _soc_table(rows)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    for r in rows.values():
        for key in ("controlgym_true_x0", "controlgym_from_mean"):
            if key in r:
                r[key] = {k: v for k, v in r[key].items() if k not in ("costs", "costs_run")}
    out.write_text(json.dumps({"envs": rows, "runs": args.runs, "seeds": args.seeds,
                               "seconds": time.perf_counter() - t_all}, indent=1, default=float))
    print(f"wrote {out} ({time.perf_counter() - t_all:.0f} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
