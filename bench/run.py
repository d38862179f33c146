"""Benchmarks of soc_cli's hot paths; writes a JSON report (``make bench``).

Speed and memory are measured here, never asserted in unit tests. Each case reports wall time
(best of a few repeats), black-box state-steps per second where it applies, and the peak of
numpy's traced allocations (tracemalloc sees numpy's buffers) — the number that shows memory
grows like ``m * n_x`` and never like ``n_x**2``.

heat1d.step runs once per step kernel (``kernel``: numba, lapack; see soc_cli/models/tridiag.py) and
reports ``state_updates_per_s`` (rollouts x grid points per second). numba's scratch is allocated
by numpy, so tracemalloc sees it too. heat1d.first_step is numba's first-call cost in a fresh
process, with an empty and with a warm cache.

The pipeline cases (bench/pipeline.py) run ``soc run``'s stages in a fresh process each: the paper
config (target <= 10 s), heat1d with n = 1000 (<= 30 s), heat2d_100 (<= 40 s), heat3d_20
(<= 2 min) and, with ``--huge``, heat2d_1000 (<= 5 min, peak RSS <= 4 GB) and heat3d_100
(<= 10 min, <= 6 GB), each stage with the model's share of its wall and CPU time (the table
printed last); and the optimizers side by side on the paper's problem (model steps to reach the
same costs). heat3d.step is heat3d's step throughput per kernel at 8,000 and 10^6 states.

Usage: python bench/run.py [--out runs/bench.json] [--quick] [--huge]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import pipeline  # noqa: E402  (bench/pipeline.py)

from soc_cli import __version__, build_model, load_config
from soc_cli.models import tridiag
from soc_cli.numerics.planning import enkf
from soc_cli.numerics.identification.markov import impulse_experiments
from soc_cli.numerics.planning.optimize import KnotBasis, Objective
from soc_cli.numerics.identification.tvera import roundoff_floor, tvera
from soc_cli.numerics.planning.belief import make_evaluator
from soc_cli.stages.optimize import ensemble_noise
from soc_cli.stages.problem import build_problem


def measure(fn, repeats: int = 3) -> tuple[float, int]:
    """Best wall time over ``repeats`` and the peak traced allocation of one call."""
    fn()  # warm-up (imports, caches)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    tracemalloc.start()
    fn()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return best, peak


def bench_heat1d_step(n: int, batch: int, kernel: str) -> dict:
    """Step throughput of one kernel; each timing covers >= 10^6 state updates (several calls at small B)."""
    model = build_model({"name": "heat1d", "params": {"n": n}})
    rng = np.random.default_rng(0)
    x = rng.uniform(100.0, 150.0, (batch, n))
    u = rng.uniform(0.0, 5.0, (batch, model.n_u))
    calls = max(1, 10**6 // (batch * n))

    def run():
        for _ in range(calls):
            model.step(x, u, 0)

    with tridiag.use_kernel(kernel):
        seconds, peak = measure(run, repeats=5)
    seconds /= calls
    return {"case": "heat1d.step", "kernel": kernel, "n_x": n, "batch": batch, "seconds": seconds,
            "state_updates_per_s": batch * n / seconds, "ns_per_state_step": seconds / (batch * n) * 1e9,
            "peak_bytes": peak, "peak_bytes_per_rollout_state": peak / (batch * n)}


def bench_heat3d_step(n: int, batch: int, kernel: str) -> dict:
    """heat3d's step throughput (three tridiagonal sweeps per step) of one kernel."""
    model = build_model({"name": "heat3d", "params": {"n": n, "dt": 1.0}})
    rng = np.random.default_rng(0)
    x = rng.uniform(100.0, 150.0, (batch, model.n_x))
    u = rng.uniform(0.0, 5.0, (batch, model.n_u))
    calls = max(1, 4 * 10**6 // (batch * model.n_x))

    def run():
        for _ in range(calls):
            model.step(x, u, 0)

    with tridiag.use_kernel(kernel):
        seconds, peak = measure(run, repeats=3)
    seconds /= calls
    return {"case": "heat3d.step", "kernel": kernel, "n_x": model.n_x, "batch": batch, "seconds": seconds,
            "state_updates_per_s": batch * model.n_x / seconds, "ms_per_rollout_step": seconds / batch * 1e3,
            "peak_bytes": peak, "peak_bytes_per_rollout_state": peak / (batch * model.n_x)}


def bench_threads_step(name: str, n: int, batch: int, steps: int = 10) -> dict:
    """A built-in model's compiled step on one and on two threads (SOC_MODEL_THREADS), as the
    stages call it: each step stepping the previous one's result (its output array recycled,
    numerics/buffers.py), after two warm-up steps; wall and CPU (user, system) per rollout-step."""
    import resource

    from soc_cli.numerics import threads

    model = build_model({"name": name, "params": {"n": n, "dt": 1.0}})
    x0 = np.random.default_rng(0).uniform(100.0, 150.0, (batch, model.n_x))
    u = np.full((batch, model.n_u), 5.0)
    out = {"case": f"{name}.step_threads", "n_x": model.n_x, "batch": batch}
    for count in (1, 2):
        with threads.use_threads(count):
            x = model.step(model.step(x0, u, 0), u, 1)
            r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
            for k in range(steps):
                x = model.step(x, u, k)
            wall, r1 = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF)
        per = 1e3 / (steps * batch)
        out[f"threads_{count}"] = {"ms_per_rollout_step": wall * per,
                                   "user_ms_per_rollout_step": (r1.ru_utime - r0.ru_utime) * per,
                                   "sys_ms_per_rollout_step": (r1.ru_stime - r0.ru_stime) * per}
    out["speedup"] = out["threads_1"]["ms_per_rollout_step"] / out["threads_2"]["ms_per_rollout_step"]
    return out


_FIRST_STEP = """
import time, numpy as np
t0 = time.perf_counter()
from soc_cli.models.heat1d import Heat1D
model = Heat1D(n=100)
t1 = time.perf_counter()
model.step(np.full((4, 100), 120.0), np.ones((4, model.n_u)), 0)
print(time.perf_counter() - t1)
"""


def bench_numba_first_step() -> dict:
    """Seconds of the first heat1d step in a fresh process: numba's import + compile (empty
    cache), then import + cache load (the cache the first process wrote)."""
    times = {}
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache, SOC_KERNEL="numba")
        for label in ("compile_seconds", "cached_seconds"):
            done = subprocess.run([sys.executable, "-c", _FIRST_STEP], env=env, check=True,
                                  capture_output=True, text=True)
            times[label] = float(done.stdout.split()[-1])
    return {"case": "heat1d.first_step", "kernel": "numba", "n_x": 100, **times}


def belief(cfg, model):
    """The cost, the ensemble's noise and the initial mean of a config, as the optimize stage has them."""
    problem = build_problem(cfg, model)
    return problem.cost, ensemble_noise(cfg, problem), model.initial_state()


def bench_enkf(n: int, m: int, N: int) -> dict:
    """One belief rollout (m members + the nominal) at state size n."""
    cfg = load_config("configs/heat1d_paper.yaml").with_overrides(
        {"horizon.steps": N, "optimize.ensemble_size": m, "cost.hold_start": 0.0, "model.params": {"n": n}})
    model = build_model(cfg.model)
    cost, noise, x0 = belief(cfg, model)
    U = np.full((1, N, model.n_u), 1.0)
    state_cost = lambda k, mu, tr: cost.state_term(k, mu)  # noqa: E731
    seconds, peak = measure(lambda: enkf.propagate(model, U, x0, noise, state_cost, cost.control_term), repeats=1)
    steps = N * (m + 1)
    return {"case": "enkf.propagate", "n_x": n, "ensemble_size": m, "N": N, "seconds": seconds,
            "state_steps_per_s": steps / seconds, "peak_bytes": peak,
            "peak_bytes_over_m_nx": peak / ((m + 1) * n * 8)}


def bench_gradient(spacing: int) -> dict:
    """One finite-difference gradient of the paper's optimize problem (all rollouts batched)."""
    cfg = load_config("configs/heat1d_paper.yaml")
    model = build_model(cfg.model)
    cost, noise, x0 = belief(cfg, model)
    evaluate = make_evaluator(model, cost, noise, x0, 10**6)
    basis = KnotBasis(cfg.horizon.steps, spacing)
    obj = Objective(evaluate, basis, model.n_u, cfg.optimize.fd_step, cost.u_lower, cost.u_upper)
    z = np.full((basis.knots.size, model.n_u), 1.0)
    seconds, peak = measure(lambda: obj.value_and_grad(z), repeats=1)
    steps = obj.model_steps // obj.evaluations
    return {"case": "optimize.gradient", "knot_spacing": spacing, "parameters": int(z.size),
            "seconds": seconds, "model_steps": int(steps), "state_steps_per_s": steps / seconds,
            "peak_bytes": peak}


def bench_identify() -> dict:
    """Impulse experiments + TV-ERA at the paper's size, around a constant control."""
    cfg = load_config("configs/heat1d_paper.yaml")
    model = build_model(cfg.model)
    N, p, q = cfg.horizon.steps, cfg.identify.p, cfg.identify.q
    u = np.full((N, model.n_u), 1.0)
    out = {}

    def run():
        exp = impulse_experiments(model, model.initial_state(), u, 0.01, N + p - 1)
        floor = roundoff_floor(float(np.abs(exp.y_nominal).max()), 0.01, p, q, model.n_y, model.n_u)
        out["rz"] = tvera(exp.markov, N, p, q, 1e-8, floor)
        out["steps"] = exp.model_steps

    seconds, peak = measure(run, repeats=1)
    return {"case": "identify", "N": N, "p": p, "q": q, "seconds": seconds, "model_steps": int(out["steps"]),
            "order": int(out["rz"].order.max()), "peak_bytes": peak}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/bench.json")
    parser.add_argument("--quick", action="store_true", help="small micro cases only (no pipelines)")
    parser.add_argument("--huge", action="store_true",
                        help="also the 10^6-state cases (heat2d_1000 and heat3d_100: ~5 min and ~3.3 GB each on 2 cores)")
    args = parser.parse_args()
    steps = [(100, 1), (100, 100), (100, 1000), (100, 10_000), (1000, 1000), (10_000, 51)]
    cases = [
        *(lambda n=n, b=b, k=k: bench_heat1d_step(n, b, k) for n, b in steps for k in tridiag.available()),
        *([bench_numba_first_step] if "numba" in tridiag.available() else []),
        lambda: bench_enkf(1_000, 50, 20),
        lambda: bench_enkf(10_000, 50, 10),
        lambda: bench_identify(),
        lambda: bench_gradient(10),
    ]
    if not args.quick:
        cases += [
            *(lambda k=k: bench_heat1d_step(1_000_000, 8, k) for k in tridiag.available()),
            lambda: bench_enkf(100_000, 20, 5),
            lambda: pipeline.bench_optimizers(),
            lambda: pipeline.bench_pipeline("paper"),
            lambda: pipeline.bench_pipeline("paper_sensors"),
            lambda: pipeline.bench_pipeline("heat1d_1000"),
            lambda: pipeline.bench_pipeline("heat2d_100"),
            *(lambda n=n, b=b, k=k: bench_heat3d_step(n, b, k) for n, b in ((20, 100), (100, 2))
              for k in tridiag.available()),
            lambda: pipeline.bench_pipeline("heat3d_20"),
        ]
    if args.huge:
        cases.append(lambda: bench_threads_step("heat2d", 1000, 20))
        cases.append(lambda: bench_threads_step("heat3d", 100, 20))
        cases.append(lambda: pipeline.bench_pipeline("heat2d_1000"))
        cases.append(lambda: pipeline.bench_pipeline("heat3d_100"))
    results = []
    for case in cases:
        res = case()
        print(json.dumps(res)[:400])
        results.append(res)
    report = {
        "soc_version": __version__, "python": platform.python_version(), "numpy": np.__version__,
        "machine": platform.machine(), "cores": os.cpu_count(), "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "results": results,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(step_table(results))
    print(pipeline.table(results))
    print(pipeline.share_table(results))
    print(f"wrote {out}")


def step_table(results: list[dict]) -> str:
    """heat1d step throughput, M state-updates/s, by kernel and batch."""
    rows = [r for r in results if r["case"] == "heat1d.step"]
    kernels = sorted({r["kernel"] for r in rows})
    lines = ["| n_x | B | " + " | ".join(f"{k} [M/s]" for k in kernels) + " |",
             "|---:|---:|" + "---:|" * len(kernels)]
    for n, b in dict.fromkeys((r["n_x"], r["batch"]) for r in rows):
        cells = [next((f"{r['state_updates_per_s'] / 1e6:.0f}" for r in rows
                       if (r["n_x"], r["batch"], r["kernel"]) == (n, b, k)), "-") for k in kernels]
        lines.append(f"| {n:,} | {b:,} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
