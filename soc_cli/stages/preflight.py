"""Size preflight: each stage's memory (and the oracle's time) estimated from the config and the
model's sizes, before any work, and refused past this machine's available memory.

An absurd value (``evaluate.runs: 1e12``, ``horizon.steps: 1e9``) must be one line naming the
estimate and the key to change, exit 2, before anything is computed or written — not a
MemoryError (or the kernel's OOM killer) minutes later with artifacts already replaced. The
estimates model the arrays a stage holds at its peak (their exact byte counts where the arrays
are known, the batch budgets where the model's own work is); they are meant within a factor
of about 2 of the measured peak, and they use Python integers, so no value overflows.

Each stage's ``check(cfg, problem)`` calls :func:`check_stage`; the problem itself (the task's
per-step arrays and the nominal, which every stage holds) is checked by :func:`check_problem`
before it is built. ``soc run`` runs every stage's check before the first stage starts.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from functools import lru_cache

from ..config import Config
from ..errors import ConfigError

__all__ = ["Need", "total_bytes", "stage_needs", "problem_needs", "check_stage", "check_problem", "check_oracle",
           "available_memory", "oracle_estimate", "fmt_bytes"]

_F = 8                    # bytes of a float64
_SEED_CHILD = 400         # bytes of one SeedSequence child (the Monte Carlo spawns one per run; measured 378)
_BATCH_BYTES = 512 * 2**20   # a model call's budget when batch_size is null (common.batch_limit)
_PER_ROLLOUT = 8 * _F        # per rollout and state: a few state-sized temporaries (common.batch_limit)


@dataclass(frozen=True)
class Need:
    """One term of a stage's memory: ``bytes`` for ``what``, grown by config ``key``; terms of a
    ``phase`` exist only while it runs (a stage's peak is its lasting terms plus its largest phase)."""

    key: str
    what: str
    bytes: int
    phase: str = ""


def total_bytes(needs: list[Need]) -> int:
    """The peak of ``needs``: the lasting terms plus the largest phase's."""
    phases: dict[str, int] = {}
    for n in needs:
        if n.phase:
            phases[n.phase] = phases.get(n.phase, 0) + n.bytes
    return sum(n.bytes for n in needs if not n.phase) + max(phases.values(), default=0)


def fmt_bytes(n: int) -> str:
    """``1.2 GiB``, ``35 MiB``, ``12 KiB``, ``7.3e+05 GiB`` (absurd sizes stay one short number)."""
    gib = n / 2**30
    if gib >= 1e5:
        return f"{gib:.2g} GiB"
    if gib >= 100:
        return f"{gib:.0f} GiB"
    if gib >= 1:
        return f"{gib:.1f} GiB"
    if n >= 2**20:
        return f"{n / 2**20:.0f} MiB"
    return f"{n / 2**10:.0f} KiB"


def available_memory() -> int | None:
    """Bytes this machine can give now: ``MemAvailable`` of /proc/meminfo, else the free pages."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def _rows(configured: int | None, n_x: int, wanted: int) -> int:
    """Rollouts in one model call: the configured batch or the budget's, at most ``wanted``."""
    batch = configured if configured is not None else max(1, _BATCH_BYTES // (_PER_ROLLOUT * n_x))
    return max(1, min(int(batch), int(wanted)))


def problem_needs(cfg: Config, model) -> list[Need]:
    """The task's per-step arrays (weights, hold mask, bounds: about 8 of N + 1) and the nominal
    ``x (N+1, n_x)``, ``y``, ``u`` with the belief's mean and spread, which every stage holds."""
    N, n_x, n_u, n_y = int(cfg.horizon.steps), model.n_x, model.n_u, model.n_y
    return [Need("horizon.steps", f"the nominal over {N} steps",
                 _F * (8 * (N + 1) + 3 * (N + 1) * n_x + (N + 1) * n_y + N * n_u))]


def _optimize(cfg: Config, model) -> list[Need]:
    from ..numerics.planning.optimize import MEMORY_BUDGET, OPTIMIZERS, n_parameters, select_method

    opt, N = cfg.optimize, int(cfg.horizon.steps)
    n_x, n_u, n_y = model.n_x, model.n_u, model.n_y
    E = int(opt.ensemble_size)
    method = opt.method
    if method == "auto":
        try:
            method = select_method(N, n_x, n_u, opt.knot_spacing, budget=MEMORY_BUDGET)
        except ValueError:   # refused by the stage's own check, which runs first
            method = min((s for s in OPTIMIZERS if OPTIMIZERS[s].auto_rank is not None),
                         key=lambda s: OPTIMIZERS[s].auto_rank)
    spec = OPTIMIZERS[method]
    spacing = min(opt.knot_spacing or spec.knot_spacing, max(N - 1, 1))
    P = n_parameters(N, n_u, spacing)
    rows = _rows(opt.batch_size, n_x, (P + 1) * (E + 1))
    return [
        Need("optimize.ensemble_size", f"the ensemble's common noise and initial states ({E} members)",
             _F * E * (n_x + N * n_u + (N + 1) * n_y)),
        Need("optimize.ensemble_size", "the ensembles in one model call",
             _PER_ROLLOUT * n_x * max(rows, E + 1)),
        Need("optimize.knot_spacing", f"{method}'s own arrays ({P} parameters)", int(spec.memory_bytes(P, N, n_x, n_u))),
    ]


def _identify(cfg: Config, model) -> list[Need]:
    ident, N = cfg.identify, int(cfg.horizon.steps)
    n_x, n_u, n_y = model.n_x, model.n_u, model.n_y
    p, q = _window(ident, N)
    perf = ident.performance_outputs
    r_z = 0 if perf is None else min(int(perf.modes), n_x)
    n_out = n_y + r_z
    K = N + p - 1
    n_exp = n_u * N * (2 if ident.difference == "central" else 1)
    rows = _rows(ident.batch_size, n_x, n_exp + 1)
    r = min(p * n_out, q * n_u) if ident.order == "auto" else int(ident.order)
    signs = 2 if ident.difference == "central" else 1
    chunk = min(rows, n_exp)
    needs = [
        Need("identify.p", f"the Markov parameters ({K + 1} x {N} x {n_out} x {n_u})", _F * (K + 1) * N * n_out * n_u),
        # each experiment's output differences over K + 1 steps, kept until they are added up,
        # and a chunk's responses with their temporaries (about 8 copies), its states
        Need("identify.p", f"the {n_exp} experiments' output differences", _F * (K + 1) * N * n_u * n_out * signs,
             "experiments"),
        Need("identify.batch_size", f"one chunk of {chunk} experiments over {K + 1} steps",
             8 * _F * (K + 1) * chunk * n_out + _PER_ROLLOUT * n_x * rows, "experiments"),
        # every step's Hankel matrix with its SVD factors
        Need("identify.p", f"{N} Hankel matrices ({p * n_out} x {q * n_u}) and their SVDs",
             3 * _F * N * p * n_out * q * n_u, "tvera"),
        Need("identify.q", f"the ROM and its Markov parameters (order up to {r})",
             _F * (N * r * (r + n_u) + (N + 1) * n_out * r + (N + 1) * N * n_out * n_u), "tvera"),
    ]
    if r_z:
        needs.append(Need("identify.performance_outputs.modes", f"the POD of the field ({r_z} modes)",
                          4 * _F * n_x * max(r_z, chunk), "experiments"))
    return needs


def _design(cfg: Config, model) -> list[Need]:
    ident, N = cfg.identify, int(cfg.horizon.steps)
    n_u, n_y = model.n_u, model.n_y
    n_out = n_y + (0 if ident.performance_outputs is None else int(ident.performance_outputs.modes))
    r = min(_window(ident, N)[0] * n_out, _window(ident, N)[1] * n_u) if ident.order == "auto" else int(ident.order)
    # rom.h5's A read, gains.h5's S, P, Q written: (N+1) r^2 each; the gains are smaller.
    return [Need("identify.q", f"the ROM's Riccati matrices (order up to {r})",
                 _F * (4 * (N + 1) * r * r + N * r * (n_u + n_y) * 2))]


def _evaluate(cfg: Config, model) -> list[Need]:
    from ..numerics.control.controllers import CONTROLLERS, oracle_bytes

    ev, N = cfg.evaluate, int(cfg.horizon.steps)
    n_x, n_u, n_y = model.n_x, model.n_u, model.n_y
    runs = int(ev.runs)
    n_c = len(ev.controllers)
    rows = _rows(ev.batch_size, n_x, runs)
    ident = cfg.identify
    n_out = n_y + (0 if ident.performance_outputs is None else int(ident.performance_outputs.modes))
    r = min(_window(ident, N)[0] * n_out, _window(ident, N)[1] * n_u) if ident.order == "auto" else int(ident.order)
    needs = [
        Need("evaluate.runs", f"{runs} runs' costs and seeds", runs * (n_c * 2 * _F + _SEED_CHILD)),
        Need("evaluate.batch_size", f"one batch of {rows} runs (states and noise)",
             rows * (_PER_ROLLOUT * n_x + _F * (N * n_u + (N + 1) * n_y))),
        Need("horizon.steps", f"the statistics of {n_c} controllers over {N} steps",
             _F * n_c * 6 * (N + 1) * (n_x + n_u)),
        Need("identify.q", f"the ROM and its gains (order up to {r})", _F * 5 * (N + 1) * r * (r + n_y + n_u)),
    ]
    if "mpc" in ev.controllers:
        H = min(int(ev.mpc.horizon), N)
        m = H * n_u
        needs.append(Need("evaluate.mpc.horizon", f"mpc's condensed QPs ({N} of {m} x {m})",
                          _F * N * (3 * m * m + m * r)))
    if any(CONTROLLERS[c].full_order for c in ev.controllers):
        needs.append(Need("evaluate.oracle_max_states", f"the oracle's Jacobians and gains at n_x = {n_x}",
                          oracle_bytes(N, n_x, n_u, n_y)))
    return needs


_STAGES = {"optimize": _optimize, "identify": _identify, "design": _design, "evaluate": _evaluate}


def stage_needs(cfg: Config, model, stage: str) -> list[Need]:
    """The terms of ``stage``'s memory estimate (the nominal and the task's arrays included)."""
    return problem_needs(cfg, model) + _STAGES[stage](cfg, model)


def _value(cfg: Config, key: str):
    obj = cfg
    for part in key.split("."):
        obj = getattr(obj, part, None)
    return obj


def _refuse(what: str, needs: list[Need], cfg: Config, available: int) -> None:
    total = total_bytes(needs)
    top = max(needs, key=lambda n: n.bytes)
    value = _value(cfg, top.key)
    raise ConfigError(
        f"{top.key}: {what} needs about {fmt_bytes(total)} of memory ({top.what}: {fmt_bytes(top.bytes)}"
        f"{'' if value is None else f', {top.key} = {value}'}), more than the {fmt_bytes(available)} "
        f"available on this machine; lower {top.key}"
    )


def check_problem(cfg: Config, model, available: int | None = None) -> None:
    """Refuse a horizon whose per-step arrays alone cannot fit (before the problem is built)."""
    available = available_memory() if available is None else available
    needs = problem_needs(cfg, model)
    if available is not None and total_bytes(needs) > available:
        _refuse("the task and its nominal", needs, cfg, available)


def check_stage(cfg: Config, model, stage: str, available: int | None = None) -> None:
    """Refuse ``stage`` when its estimate exceeds the available memory (ConfigError naming the
    estimate and the key of its largest term); the oracle also against its state limit."""
    if stage == "evaluate":
        check_oracle(cfg, model)
    available = available_memory() if available is None else available
    needs = stage_needs(cfg, model, stage)
    if available is not None and total_bytes(needs) > available:
        _refuse(stage, needs, cfg, available)


@lru_cache(maxsize=1)
def _flop_rate() -> float:
    """Flops per second of one BLAS thread here: the best of three 256 x 256 products (~1 ms)."""
    import numpy as np
    from threadpoolctl import threadpool_limits

    a = np.ones((256, 256))
    best = float("inf")
    with threadpool_limits(1, user_api="blas"):
        for _ in range(3):
            t = time.perf_counter()
            a @ a
            best = min(best, time.perf_counter() - t)
    return 2 * 256**3 / max(best, 1e-6)


def oracle_estimate(cfg: Config, model) -> tuple[int, float, int]:
    """The oracle's peak bytes, seconds of linear algebra here (Riccati passes and its filter in
    the runs) and model steps of its linearization."""
    from ..numerics.control.controllers import oracle_bytes, oracle_flops

    N, n_x = int(cfg.horizon.steps), model.n_x
    seconds = oracle_flops(N, n_x, int(cfg.evaluate.runs)) / _flop_rate()
    return oracle_bytes(N, n_x, model.n_u, model.n_y), seconds, N * 2 * (n_x + model.n_u)


def check_oracle(cfg: Config, model) -> None:
    """Refuse a full-order controller above ``evaluate.oracle_max_states`` (null: no limit),
    naming its estimated memory and time."""
    from ..numerics.control.controllers import CONTROLLERS

    ev = cfg.evaluate
    limit = ev.oracle_max_states
    for name in ev.controllers:
        if CONTROLLERS[name].full_order and limit is not None and model.n_x > limit:
            memory, seconds, steps = oracle_estimate(cfg, model)
            raise ConfigError(
                f"evaluate.oracle_max_states: {name} at n_x = {model.n_x} states (above the limit "
                f"{limit}) would hold about {fmt_bytes(memory)} and take about {_seconds(seconds)} of "
                f"Riccati passes and filtering here, plus {steps:,} model steps of linearization; drop "
                f"{name} from evaluate.controllers, or raise evaluate.oracle_max_states (null = no limit)"
            )


def _seconds(s: float) -> str:
    if s < 120:
        return f"{s:.0f} s"
    if s < 7200:
        return f"{s / 60:.0f} min"
    return f"{s / 3600:.2g} h"


def _window(ident, N: int) -> tuple[int, int]:
    """The largest Hankel window identify may use: ``(p, q)`` as set, ``auto`` up to
    ``identify.max_window`` (``q`` at most ``N``), as :func:`soc_cli.stages.identify.windows`."""
    p = ident.max_window if ident.p == "auto" else int(ident.p)
    q = min(N, ident.max_window) if ident.q == "auto" else int(ident.q)
    return p, q
