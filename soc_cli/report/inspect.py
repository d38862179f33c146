"""``soc inspect``: a human-readable summary of any artifact."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ..artifacts import LazyArray, load_artifact
from ..errors import elide, is_long
from ..rundir import reading

# Datasets above this stay on disk (a 10^6-state run: state-sized datasets of ~0.5 GB each).
LAZY_BYTES = 256 * 2**20

__all__ = ["describe"]


def _fmt_array(name: str, value) -> str:
    if isinstance(value, dict):
        return f"  {name}/ (group: {', '.join(value)})"
    if isinstance(value, LazyArray):   # a state-sized dataset of a large run: not read
        return f"  {name:<16} {str(value.shape):<22} {value.dtype} (not read: {value.size * value.dtype.itemsize / 2**20:,.0f} MiB)"
    arr = np.asarray(value)
    if arr.ndim == 0:
        return f"  {name} = {arr.item()!r}"
    finite = arr[np.isfinite(arr)] if arr.dtype.kind == "f" else arr
    rng = f" range [{finite.min():.4g}, {finite.max():.4g}]" if finite.size and arr.dtype.kind in "fiu" else ""
    return f"  {name:<16} {str(arr.shape):<22} {arr.dtype}{rng}"


def _nominal(art) -> list[str]:
    a = art.attrs
    ch = np.asarray(art["cost_history"])
    sh = np.asarray(art["steps_history"])
    lines = [
        f"optimizer: {a.get('method')}, {a.get('iterations')} iterations, "
        f"{'converged' if a.get('converged') else 'not converged'} ({a.get('message', '')})",
        f"cost: {ch[0]:.6g} -> {a.get('cost'):.6g}; model steps {int(a.get('model_steps', 0)):,}",
        "cost history (iteration: cost, cumulative model steps):",
    ]
    picks = sorted(set(np.linspace(0, ch.size - 1, min(ch.size, 8)).astype(int)))
    lines += [f"  {i:4d}: {ch[i]:.6g}  {int(sh[i]):,}" for i in picks]
    if "cost_resolved" in a:
        lines.append(f"cost in force (config over the model's default): {elide(a['cost_resolved'])}")
    return lines


def _rom(art) -> list[str]:
    a = art.attrs
    order = np.asarray(art["order"])
    sv = np.asarray(art["singular_values"])
    lines = [
        f"p = {a.get('p')}, q = {a.get('q')}, impulse = {a.get('impulse')}, "
        f"difference = {a.get('difference', 'forward')}, model steps {int(a.get('model_steps', 0)):,}",
        f"ROM order: max {order.max()}, min {order.min()}; markov_rel_error = {a.get('markov_rel_error'):.3e}",
        f"order selection: rank_tol = {a.get('rank_tol')}, round-off floor = {a.get('roundoff_floor', float('nan')):.3g}",
    ]
    N = order.size - 1
    # Order over time, run-length encoded: "0@0 5@1 10@2 20@3..247 ..."
    runs, start = [], 0
    for k in range(1, N + 2):
        if k == N + 1 or order[k] != order[start]:
            runs.append(f"{order[start]}@{start}" + (f"..{k - 1}" if k - 1 > start else ""))
            start = k
    shown = " ".join(runs) if len(runs) <= 20 else (
        " ".join(runs[:12]) + " ... " + " ".join(runs[-4:]) + f" ({len(runs)} runs)")
    lines.append("order over time (order@steps): " + shown)
    k = N // 2
    s = sv[k]
    if s.size and s[0] > 0:
        norm = s / s[0]
        shown = " ".join(f"{v:.1e}" for v in norm[:30])
        lines.append(f"normalized Hankel singular values at k = {k} (first 30): {shown}")
    return lines


def _gains(art) -> list[str]:
    L = np.asarray(art["L"])
    K = np.asarray(art["K"])
    return [f"gains: max |L| = {np.abs(L).max():.3g}, max |K| = {np.abs(K).max():.3g}"]


def _evaluation(art) -> list[str]:
    lines = []
    for name, group in art.data.items():
        if not isinstance(group, dict) or "cost" not in group:
            continue
        cost = np.asarray(group["cost"], float)
        # The sample std, as summary.json reports it.
        std = cost.std(ddof=1) if cost.size > 1 else 0.0
        line = f"{name}: expected cost {cost.mean():.6g} +/- {std:.3g} (std) over {cost.size} runs"
        if "in_band" in group:
            line += f", in band {np.mean(group['in_band']):.1%}"
        lines.append(line)
    return lines


_DETAIL = {"nominal": _nominal, "rom": _rom, "gains": _gains, "evaluation": _evaluation}


# Stages that draw no random numbers: their artifact carries the seed of the nominal it was
# made from (older ones: -1 or none).
_INHERITED = {"rom", "gains"}


def _seed(value: Any, kind: str) -> str:
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value >= 0:
        if kind in _INHERITED:
            return f"seed {int(value)} (the optimize seed of its nominal; this stage draws no random numbers)"
        return f"seed {int(value)}"
    return "seed: none (this stage draws no random numbers)"


def _overrides(value: Any) -> str | None:
    """The command-line overrides line, or None when there were none."""
    if isinstance(value, str):
        try:
            value = json.loads(value)
        except ValueError:
            return f"overrides (command line): {value}"
    if not value:
        return None
    if not isinstance(value, dict):
        return f"overrides (command line): {value}"
    shown = (f"{key} = {v if isinstance(v, str) else elide(v) if is_long(v) else json.dumps(v)}"
             for key, v in value.items())
    return "overrides (command line): " + ", ".join(shown)


def _config_text(text: str) -> str:
    """The resolved config as stored, its long lists (a plugin's 900 sensor nodes) elided."""
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError:
        return text
    if not is_long(data):
        return text

    def shorten(node):
        if isinstance(node, dict):
            return {k: shorten(v) for k, v in node.items()}
        if isinstance(node, list):
            return elide(node) if is_long(node) else node
        return node

    return yaml.safe_dump(shorten(data), sort_keys=False, width=10**6)


def describe(path: str | Path, show_config: bool = True) -> str:
    """A text summary of the artifact at ``path`` (any kind).

    Raises
    ------
    ArtifactError
        Not found, not HDF5, not a soc artifact, or damaged.
    """
    path = Path(path)
    with reading(path.parent):    # never a file of a half-published set
        art = load_artifact(path, lazy_bytes=LAZY_BYTES)
    a = art.attrs
    lines = [
        f"{path}: {a.get('schema')}",
        f"created {a.get('created')} by soc {a.get('soc_version')}; {_seed(a.get('seed'), art.kind)}",
        f"config_sha256 {a.get('config_sha256')}",
    ]
    overrides = _overrides(a.get("overrides"))
    if overrides:
        lines.append(overrides)
    env = a.get("environment")
    if isinstance(env, dict) and env:
        lines.append("environment: " + ", ".join(f"{k} {v}" for k, v in sorted(env.items())))
    forced = a.get("forced")
    if isinstance(forced, list) and forced:
        lines += [f"made with --force past: {text}" for text in forced]
    for name, sha in art.upstream.items():
        lines.append(f"upstream {name} sha256 {sha}")
    lines += _DETAIL[art.kind](art)
    lines.append("datasets:")
    lines += [_fmt_array(name, value) for name, value in art.data.items()]
    if show_config:
        lines.append("resolved config:")
        lines += ["  " + line for line in _config_text(a["config_yaml"]).rstrip().splitlines()]
    return "\n".join(lines)
