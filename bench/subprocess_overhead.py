"""What the subprocess protocol costs per call: heat1d in-process against the same model in a child.

For B = 1, 100, 1000 rollouts of heat1d (n = 100 by default) it times ``step`` and ``observe``
through :func:`soc_cli.build_model` three ways: the built-in (in-process, numba kernel), the C
example (examples/heat1d_c, built if missing), and the Python protocol server of the tests
(tests/plugins/proto_server.py serving the built-in: the same arithmetic, so its extra time is
the protocol's alone). Each figure is the median of many calls, in microseconds per call; the
overhead is the child's time minus the in-process time. Results go to stdout (a table) and,
with ``--out``, to a JSON file.

Usage: python bench/subprocess_overhead.py [--n 100] [--out runs/subprocess_overhead.json]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from soc_cli import build_model  # noqa: E402


def per_call_us(fn, min_seconds: float = 0.3, min_calls: int = 20) -> float:
    """Median wall time of one call, in microseconds."""
    fn()
    times = []
    start = time.perf_counter()
    while len(times) < min_calls or time.perf_counter() - start < min_seconds:
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e6 * float(np.median(times))


def c_example() -> Path | None:
    binary = ROOT / "examples" / "heat1d_c" / "heat1d"
    if not binary.exists() and shutil.which("cc") and shutil.which("make"):
        subprocess.run(["make", "-s", "-C", str(binary.parent)], check=True)
    return binary if binary.exists() else None


def run(n: int) -> list[dict]:
    params = {"n": n}
    models = {"in-process": build_model({"name": "heat1d", "params": params})}
    binary = c_example()
    if binary is not None:
        models["C child"] = build_model({"command": [str(binary)], "params": params})
    models["Python child"] = build_model({"command": [sys.executable, str(ROOT / "tests/plugins/proto_server.py")],
                                          "params": {"model": "heat1d", **params}})
    rng = np.random.default_rng(0)
    rows = []
    for B in (1, 100, 1000):
        x = 100.0 + 50.0 * rng.random((B, n))
        u = rng.random((B, 5))
        row = {"B": B}
        for name, model in models.items():
            row[f"{name} step"] = per_call_us(lambda m=model: m.step(x, u, 0))
            row[f"{name} observe"] = per_call_us(lambda m=model: m.observe(x))
        rows.append(row)
    for model in models.values():
        close = getattr(model.inner, "close", None)
        if close:
            close()
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=100)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    rows = run(args.n)
    names = [k[: -len(" step")] for k in rows[0] if k.endswith(" step")]
    print(f"heat1d n = {args.n}: microseconds per call (median)")
    print("| B | " + " | ".join(f"{m} step" for m in names) + " | " +
          " | ".join(f"{m} overhead/step" for m in names[1:]) + " | " + " | ".join(f"{m} observe" for m in names) + " |")
    print("|" + "---:|" * (1 + 3 * len(names) - 1))
    for row in rows:
        base = row["in-process step"]
        cells = [f"{row[f'{m} step']:.1f}" for m in names]
        cells += [f"{row[f'{m} step'] - base:+.1f}" for m in names[1:]]
        cells += [f"{row[f'{m} observe']:.1f}" for m in names]
        print(f"| {row['B']} | " + " | ".join(cells) + " |")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"n": args.n, "us_per_call": rows}, indent=2))


if __name__ == "__main__":
    main()
