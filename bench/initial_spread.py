"""The ROM filter started with the initial spread's image (P_0 = T T') against the same ROM
started at design.initial_cov = 0 (rom.h5 without T), and the full-order oracle, on the same
runs (evaluate.seed): configs/heat1d_initial_spread.yaml by default.

    python bench/initial_spread.py [CONFIG] [RUN_DIR]

Prints one JSON object (expected cost and standard error per controller, both designs)."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def soc(*args):
    subprocess.run([sys.executable, "-m", "soc_cli", *map(str, args), "--quiet"], check=True)


def per_run(run: Path) -> dict:
    with h5py.File(run / "evaluation.h5", "r") as f:
        return {k: np.asarray(f[k]["cost"]) for k in f if isinstance(f[k], h5py.Group) and "cost" in f[k]}


def row(c: np.ndarray, ref: np.ndarray) -> dict:
    d = c - ref
    return {"expected_cost": float(c.mean()), "se": float(c.std(ddof=1) / np.sqrt(c.size)),
            "minus_with_T": float(d.mean()), "minus_with_T_se": float(d.std(ddof=1) / np.sqrt(d.size))}


def main(config: Path, run: Path) -> dict:
    soc("run", "--config", config, "--run-dir", run, "--force")
    plain = run.with_name(run.name + "_no_T")
    shutil.rmtree(plain, ignore_errors=True)
    shutil.copytree(run, plain)
    with h5py.File(plain / "rom.h5", "a") as f:   # the same ROM without the image T
        for name in ("initial_factor", "initial_response"):
            del f[name]
    soc("design", "--config", config, "--run-dir", plain, "--force")
    soc("evaluate", "--config", config, "--run-dir", plain, "--force")
    a, b = per_run(run), per_run(plain)
    ref = a["closed_loop"]
    out = {f"{k}": row(v, ref) for k, v in a.items()}
    out["closed_loop_design_initial_cov_0"] = row(b["closed_loop"], ref)
    return out


if __name__ == "__main__":
    cfg = Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT / "configs" / "heat1d_initial_spread.yaml"
    out = Path(sys.argv[2]) if len(sys.argv) > 2 else ROOT / "runs" / "bench_initial_spread"
    print(json.dumps(main(cfg, out), indent=1))
