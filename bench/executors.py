"""What the executors gain and cost: ``soc run`` on local, processes and dask, 2 workers.

Two kinds of case, each run in a fresh ``soc run --force`` process per executor:

- **slow**: a plugin simulator that burns ``--row-ms`` milliseconds per rollout per step
  (tests/plugins/executor_models.py ``slow``: a finite-element code in miniature), so the
  black box is the whole cost. Reported: each stage's seconds (summary.json ``timing_s``,
  workers' start included) and its speedup over local; with ``--pod`` the slow case also
  identifies POD performance outputs (both passes of experiments).
- **overhead**: the built-in heat1d configs (smoke, paper) with ``chunk: auto``, where a step
  costs microseconds and auto keeps the work in the main process: the whole command's wall time
  against local (what choosing an executor costs when it cannot help).

The artifacts of every executor are compared with local's, dataset by dataset (``same_bits``).

Usage: python bench/executors.py [--row-ms 10] [--runs 100] [--pod] [--out runs/bench_executors.json]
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
from pathlib import Path

import h5py
import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
KINDS = ("local", "processes", "dask")
STAGES = ("optimize", "identify", "design", "evaluate")


def slow_config(row_ms: float, runs: int, pod: bool) -> dict:
    data = {
        "model": {"factory": "tests.plugins.executor_models:slow",
                  "params": {"n": 6, "row_seconds": row_ms / 1000.0}},
        "horizon": {"steps": 20},
        "noise": {"process_cov": 0.01, "measurement_cov": 0.01, "initial_cov": 0.0},
        # enough rows per lockstep step call (ensemble members, perturbed rollouts) to repay a task
        "optimize": {"max_iter": 2, "ensemble_size": 24},
        "identify": {"p": 4, "q": 4},
        "evaluate": {"runs": runs, "figures": False},
    }
    if pod:
        data["identify"]["performance_outputs"] = {"kind": "pod", "modes": 3}
    return data


def with_executor(data: dict, kind: str) -> dict:
    data = json.loads(json.dumps(data))
    if kind != "local":
        data["executor"] = {"kind": kind, "workers": 2}
    return data


def soc_run(data: dict, directory: Path, name: str) -> tuple[float, dict]:
    config = directory / f"{name}.yaml"
    config.write_text(yaml.safe_dump(data, sort_keys=False))
    run_dir = directory / name
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "soc_cli", "run", "--config", str(config), "--run-dir", str(run_dir),
                    "--force", "--quiet"], check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    summary = json.loads((run_dir / "summary.json").read_text())
    return wall, summary


def same_bits(a: Path, b: Path) -> bool:
    for kind in ("nominal", "rom", "gains", "evaluation"):
        with h5py.File(a / f"{kind}.h5", "r") as fa, h5py.File(b / f"{kind}.h5", "r") as fb:
            names: list[str] = []
            fa.visititems(lambda n, item: names.append(n) if isinstance(item, h5py.Dataset) else None)
            for n in names:
                if n not in fb or not np.array_equal(fa[n][()], fb[n][()]):
                    return False
    return True


def bench_slow(row_ms: float, runs: int, pod: bool, directory: Path) -> dict:
    base = slow_config(row_ms, runs, pod)
    out: dict = {"case": "slow" + ("_pod" if pod else ""), "row_ms": row_ms, "runs": runs, "workers": 2,
                 "executors": {}}
    for kind in KINDS:
        wall, summary = soc_run(with_executor(base, kind), directory, f"slow_{kind}")
        out["executors"][kind] = {"wall_seconds": wall,
                                  "stage_seconds": {s: summary["timing_s"].get(s) for s in STAGES}}
    local = out["executors"]["local"]
    for kind in KINDS[1:]:
        entry = out["executors"][kind]
        entry["speedup"] = {s: local["stage_seconds"][s] / entry["stage_seconds"][s]
                            for s in ("optimize", "identify", "evaluate")}
        entry["speedup"]["run"] = local["wall_seconds"] / entry["wall_seconds"]
        entry["same_bits"] = same_bits(directory / "slow_local", directory / f"slow_{kind}")
    return out


def bench_overhead(config: str, directory: Path, repeats: int = 2) -> dict:
    base = yaml.safe_load((ROOT / "configs" / config).read_text())
    base.setdefault("evaluate", {})["figures"] = False
    out: dict = {"case": f"overhead_{Path(config).stem}", "executors": {}}
    for kind in KINDS:
        walls = [soc_run(with_executor(base, kind), directory, f"{Path(config).stem}_{kind}")[0]
                 for _ in range(repeats)]
        out["executors"][kind] = {"wall_seconds": min(walls), "all_wall_seconds": walls}
    for kind in KINDS[1:]:
        out["executors"][kind]["same_bits"] = same_bits(directory / f"{Path(config).stem}_local",
                                                        directory / f"{Path(config).stem}_{kind}")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--row-ms", type=float, default=10.0)
    parser.add_argument("--runs", type=int, default=100)
    parser.add_argument("--pod", action="store_true", help="also the slow case with POD performance outputs")
    parser.add_argument("--skip-overhead", action="store_true")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    try:
        import distributed  # noqa: F401
    except ImportError:
        sys.exit("bench/executors.py: needs the dask extra (pip install -e '.[dask]')")
    results = []
    with tempfile.TemporaryDirectory(prefix="soc-bench-executors-") as tmp:
        directory = Path(tmp)
        results.append(bench_slow(args.row_ms, args.runs, False, directory))
        if args.pod:
            results.append(bench_slow(args.row_ms, args.runs, True, directory))
        if not args.skip_overhead:
            for config in ("heat1d_smoke.yaml", "heat1d_paper.yaml"):
                results.append(bench_overhead(config, directory))
    report = {"machine": {"python": platform.python_version(), "cores": os.cpu_count()}, "results": results}
    for r in results:
        print(r["case"])
        for kind, entry in r["executors"].items():
            stages = entry.get("stage_seconds")
            line = f"  {kind:<10} {entry['wall_seconds']:7.1f} s"
            if stages:
                line += "  " + "  ".join(f"{s} {stages[s]:.1f}" for s in STAGES if stages[s] is not None)
            if "speedup" in entry:
                line += "  speedup " + " ".join(f"{s} {v:.2f}x" for s, v in entry["speedup"].items())
            if "same_bits" in entry:
                line += f"  same bits {entry['same_bits']}"
            print(line)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
