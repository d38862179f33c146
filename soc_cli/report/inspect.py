"""``soc inspect``: a human-readable summary of any artifact."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..artifacts import SCHEMAS, read_artifact, schema_of
from ..errors import ArtifactError

__all__ = ["describe"]


def _fmt_array(name: str, value) -> str:
    if isinstance(value, dict):
        return f"  {name}/ (group: {', '.join(value)})"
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
        lines.append(f"cost in force (config over the model's default): {a['cost_resolved']}")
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
    lines.append("order over time (order@steps): " + " ".join(runs))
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
        cost = np.asarray(group["cost"])
        line = f"{name}: expected cost {cost.mean():.6g} +/- {cost.std():.3g} over {cost.size} runs"
        if "in_band" in group:
            line += f", in band {np.mean(group['in_band']):.1%}"
        lines.append(line)
    return lines


_DETAIL = {"nominal": _nominal, "rom": _rom, "gains": _gains, "evaluation": _evaluation}


def describe(path: str | Path, show_config: bool = True) -> str:
    """A text summary of the artifact at ``path`` (any kind)."""
    path = Path(path)
    schema = schema_of(path)
    kind = next((k for k, s in SCHEMAS.items() if s == schema), None)
    if kind is None:
        raise ArtifactError(f"{path}: schema {schema!r} is not a soc artifact schema (known: {', '.join(SCHEMAS.values())})")
    art = read_artifact(path, kind)
    a = art.attrs
    lines = [
        f"{path}: {schema}",
        f"created {a.get('created')} by soc {a.get('soc_version')}; seed {a.get('seed')}",
        f"config_sha256 {a.get('config_sha256')}",
    ]
    for name, sha in art.upstream.items():
        lines.append(f"upstream {name} sha256 {sha}")
    lines += _DETAIL[kind](art)
    lines.append("datasets:")
    lines += [_fmt_array(name, value) for name, value in art.data.items()]
    if show_config:
        lines.append("resolved config:")
        lines += ["  " + line for line in a["config_yaml"].rstrip().splitlines()]
    return "\n".join(lines)
