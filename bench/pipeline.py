"""Whole-pipeline benchmarks: ``soc run`` in a fresh process, with each stage's wall and CPU time,
the seconds inside the model (wall: the artifact's ``model_time_s``; CPU: CheckedModel's
``model_cpu_seconds``) and their share of the stage, model steps and the process's peak
resident memory after it; and the optimizers side by side.

Used by bench/run.py (``make bench``); runnable alone:
``python bench/pipeline.py --case paper --out runs/bench_pipeline.json``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]

# The stages of a pipeline in one fresh process (as `soc run`, imports included in the wall
# time); after each stage, the process's peak RSS so far (ru_maxrss is a running maximum).
_PIPELINE = """
import json, resource, sys, time
t_start = time.perf_counter()
from soc_cli import load_config
from soc_cli.artifacts import read_header
from soc_cli.stages.pipeline import preflight, stage_module
KINDS = {"optimize": "nominal", "identify": "rom", "design": "gains", "evaluate": "evaluation"}
stages, config, run_dir = sys.argv[1].split(","), sys.argv[2], sys.argv[3]
cfg = load_config(config)
problem = preflight(cfg)
def cpu():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime
for stage in stages:
    t0, c0, m0 = time.perf_counter(), cpu(), getattr(problem.model, "model_cpu_seconds", float("nan"))
    result = stage_module(stage).run(cfg, run_dir, problem=problem)
    seconds, cpu_seconds = time.perf_counter() - t0, cpu() - c0
    model_cpu = getattr(problem.model, "model_cpu_seconds", float("nan")) - m0
    art = read_header(result.path, KINDS[stage])   # the attributes only: at 10^6 states evaluation.h5
                                                   # is 4.9 GB, and reading it was the peak RSS
    model_s = float(art.attrs.get("model_time_s", float("nan")))
    wall_s = float(art.attrs.get("wall_time_s", seconds))
    print(json.dumps({"stage": stage, "seconds": seconds, "cpu_seconds": cpu_seconds,
                      "stage_wall_s": wall_s, "model_time_s": model_s,
                      "model_share": model_s / wall_s if wall_s > 0 else None,
                      "model_cpu_s": model_cpu, "model_cpu_share": model_cpu / cpu_seconds if cpu_seconds > 0 and model_cpu == model_cpu else None,
                      "model_steps": int(art.attrs.get("model_steps", 0)),
                      "peak_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024}))
print(json.dumps({"wall_seconds": time.perf_counter() - t_start, "cpu_seconds": cpu()}))
"""
STAGES = ("optimize", "identify", "design", "evaluate")

# (name, base config, changes, target wall seconds of the whole pipeline, target peak RSS bytes)
CASES = {
    # The default config: performance outputs (identify runs its experiments twice) and mpc.
    "paper": ("configs/heat1d_paper.yaml", {}, 20.0, None),
    # The paper's own method (sensor-weighted ROM, no mpc): issue 9's 10 s target.
    "paper_sensors": ("configs/heat1d_paper.yaml",
                      {"identify": {"performance_outputs": None},
                       "design": {"output_weight": 0.2, "terminal_weight": 0.2},
                       "evaluate": {"controllers": ["closed_loop", "open_loop", "oracle"]}}, 10.0, None),
    "heat1d_1000": ("configs/heat1d_paper.yaml",
                    {"model": {"params": {"n": 1000}}, "evaluate": {"runs": 200, "controllers": ["closed_loop", "open_loop"]}},
                    30.0, None),
    # issue 22's targets (2 cores, alone): 40 s; 5 min and 4 GB peak RSS
    "heat2d_100": ("configs/heat2d_100.yaml", {}, 40.0, None),
    # the same on a pool of 2 worker processes (one model thread each), against the shipped
    # local executor's two model threads in one process
    "heat2d_100_processes": ("configs/heat2d_100.yaml", {"executor": {"kind": "processes", "workers": 2}}, None, None),
    "heat2d_1000": ("configs/heat2d_1000.yaml", {}, 300.0, 4 * 10**9),
    # heat2d_1000 cut short (40 steps, 3 iterations, 50 runs; ~10 min under load): the memory and
    # the model's share at 10^6 states without the full case (its state-sized arrays are 2/3 as big)
    "heat2d_1000_short": ("configs/heat2d_1000.yaml",
                          {"horizon": {"steps": 40}, "optimize": {"max_iter": 3}, "evaluate": {"runs": 50}},
                          None, None),
    # heat3d (issue 22): 8,000 states in the normal bench, 10^6 in --huge (<= 10 min, <= 6 GB).
    "heat3d_20": ("configs/heat3d_20.yaml", {}, 120.0, None),
    "heat3d_100": ("configs/heat3d_100.yaml", {}, 600.0, 6 * 10**9),
}


def _merge(base: dict, changes: dict) -> dict:
    out = dict(base)
    for key, value in changes.items():
        out[key] = _merge(base.get(key, {}), value) if isinstance(value, dict) and isinstance(base.get(key), dict) else value
    return out


def _config(path: str, changes: dict, directory: Path, name: str) -> Path:
    data = _merge(yaml.safe_load((ROOT / path).read_text()), changes)
    out = directory / f"{name}.yaml"
    out.write_text(yaml.safe_dump(data, sort_keys=False))
    return out


def run_stages(stages, config: Path, run_dir: Path) -> tuple[list[dict], float, float]:
    """Run ``stages`` in one fresh process: per-stage records, the process's wall and CPU seconds."""
    done = subprocess.run([sys.executable, "-c", _PIPELINE, ",".join(stages), str(config), str(run_dir)],
                          cwd=ROOT, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"{stages} failed: {done.stderr.strip()[-2000:]}")
    records = [json.loads(line) for line in done.stdout.strip().splitlines() if line.startswith("{")]
    return records[:-1], records[-1]["wall_seconds"], records[-1]["cpu_seconds"]


def bench_pipeline(name: str) -> dict:
    """Every stage of one case in order (fresh run directory); the summary's headline numbers."""
    base, changes, target_s, target_rss = CASES[name]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        config = _config(base, changes, tmp, name)
        run_dir = tmp / "run"
        stages, wall, cpu = run_stages(STAGES, config, run_dir)
        summary = json.loads((run_dir / "summary.json").read_text())
    peak = max(s["peak_rss_bytes"] for s in stages)
    return {
        "case": f"pipeline.{name}", "config": base, "changes": changes, "wall_seconds": wall,
        "cpu_seconds": cpu,
        "target_seconds": target_s, "met_time": None if target_s is None else wall <= target_s, "peak_rss_bytes": peak,
        "target_rss_bytes": target_rss, "met_rss": None if target_rss is None else peak <= target_rss,
        "stages": stages,
        "controllers": {k: {m: v.get(m) for m in ("expected_cost", "in_band_fraction", "rms_error",
                                                  "saturated_fraction", "seconds")}
                        for k, v in summary["controllers"].items()},
        "rom_order": summary["rom"]["order"],
    }


def bench_optimizers(methods=(("gauss_newton_nominal", 50), ("gauss_newton", 50), ("gd", 10))) -> dict:
    """The paper's optimize problem by each method: cost against cumulative model steps, and
    the steps each needs to reach the same costs."""
    from soc_cli import load_artifact

    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for method, max_iter in methods:
            changes = {"optimize": {"method": method, "max_iter": max_iter}}
            if method == "gd":
                changes["optimize"].update({"step_size": 5e-4})
            config = _config("configs/heat1d_paper.yaml", changes, tmp, method)
            (stage,), _, _ = run_stages(["optimize"], config, tmp / method)
            nominal = load_artifact(tmp / method / "nominal.h5")
            out[method] = {"seconds": stage["seconds"], "model_steps": stage["model_steps"],
                           "iterations": int(nominal["iterations"]), "final_cost": float(nominal["cost"]),
                           "cost_history": nominal["cost_history"].tolist(),
                           "steps_history": nominal["steps_history"].tolist()}
    levels = [2000.0, 200.0, 130.0, 125.5]
    for res in out.values():
        res["steps_to_reach"] = {
            f"{level:g}": next((s for c, s in zip(res["cost_history"], res["steps_history"]) if c <= level), None)
            for level in levels}
    return {"case": "optimize.methods", "config": "configs/heat1d_paper.yaml", "methods": out}


def share_table(results: list[dict]) -> str:
    """The model's share of each stage's wall time (seconds inside the model's step and observe
    over the stage's own wall time, both from its artifact), with the stage's CPU seconds."""
    lines = ["| case | stage | wall [s] | CPU [s] | model wall [s] | model share (wall) | model CPU [s] | model share (CPU) |",
             "|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in results:
        if not r["case"].startswith("pipeline."):
            continue
        for s in r["stages"]:
            share, cpu_share = s.get("model_share"), s.get("model_cpu_share")
            lines.append(f"| {r['case'][9:]} | {s['stage']} | {s['stage_wall_s']:.1f} | {s['cpu_seconds']:.1f} | "
                         f"{s['model_time_s']:.1f} | {'n/a' if share is None else f'{share:.0%}'} | "
                         f"{s['model_cpu_s']:.1f} | {'n/a' if cpu_share is None else f'{cpu_share:.0%}'} |")
    return "\n".join(lines)


def table(results: list[dict]) -> str:
    """A short markdown table of the pipeline cases and the optimizer comparison."""
    lines = ["| case | wall [s] (target) | optimize | identify | design | evaluate | peak RSS | closed loop in band |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in results:
        if not r["case"].startswith("pipeline."):
            continue
        st = {s["stage"]: s for s in r["stages"]}
        cell = lambda s: f"{st[s]['seconds']:.1f} s / {st[s]['model_steps'] / 1e3:,.0f} K"  # noqa: E731
        band = r["controllers"].get("closed_loop", {}).get("in_band_fraction")
        target = "-" if r["target_seconds"] is None else f"{r['target_seconds']:g}"
        lines.append(f"| {r['case'][9:]} | {r['wall_seconds']:.1f} ({target}) | {cell('optimize')} | "
                     f"{cell('identify')} | {cell('design')} | {cell('evaluate')} | "
                     f"{r['peak_rss_bytes'] / 2**30:.2f} GiB | {'n/a' if band is None else f'{band:.1%}'} |")
    for r in results:
        if r["case"] != "optimize.methods":
            continue
        lines += ["", "| method | iterations | final cost | model steps | seconds | steps to cost <= 2000 / 200 / 130 / 125.5 |",
                  "|---|---:|---:|---:|---:|---|"]
        for name, m in r["methods"].items():
            reach = " / ".join("-" if v is None else f"{v / 1e3:,.0f} K" for v in m["steps_to_reach"].values())
            lines.append(f"| {name} | {m['iterations']} | {m['final_cost']:.6g} | {m['model_steps']:,} | "
                         f"{m['seconds']:.1f} | {reach} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", action="append", choices=[*CASES, "optimizers"], required=True)
    parser.add_argument("--out", default="runs/bench_pipeline.json")
    args = parser.parse_args()
    results = [bench_optimizers() if c == "optimizers" else bench_pipeline(c) for c in args.case]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(results, indent=2) + "\n")
    print(table(results))
    print(share_table(results))


if __name__ == "__main__":
    main()
