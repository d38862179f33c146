"""``cost.band_probability``: ``soc run`` plans the nominal in rounds until the closed loop is
predicted to stay in band in that share of runs.

A round runs the stages optimize -> identify -> design (their own ``run``, writing their
artifacts as they always do) with the nominal planned for ``cost.target + offset`` (the task
itself is unchanged: evaluate scores against it), then predicts the ROM-LQG's in-band share and
expected cost by a Monte Carlo on the ROM with the commands clipped as evaluate clips them
(:func:`soc_cli.numerics.control.chance.predict`). Round 0 plans on the target itself; the next
offset comes from the last prediction (:func:`~soc_cli.numerics.control.chance.propose`). The
rounds stop when the prediction meets ``p`` at the least cost it can find, when it stops
improving, after :data:`MAX_ROUNDS`, or when another round would take the pipeline past
:data:`BUDGET` times one pipeline's model steps. The best round's three artifacts are the ones
left in the run directory (kept in memory, written back atomically when a later round was worse);
each records its round and offset (``chance_round``, ``planning_offset``, and nominal.h5 the
rounds before it, ``chance_history``).

Why a mode of ``soc run`` and not a stage of its own: a round is the three planning stages
themselves, so their artifacts, checks, freshness and provenance stay what they are (``soc
identify`` alone on a round's nominal gives the same rom.h5); a separate stage would have to
rewrite the artifacts of the stages before it, and ``soc optimize`` alone cannot know the ROM and
gains the prediction needs.
"""

from __future__ import annotations

import copy
import json
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from ..artifacts import read_artifact, read_header
from ..rundir import Publication
from ..config import Config
from ..errors import ConfigError
from ..facts import STAGE
from ..numerics.control.chance import Prediction, RoundRecord, best_round, meets, predict, propose, required, reshape
from ..numerics.control.controllers import LQGController
from ..numerics.cost import TaskCost
from ..progress import Progress
from .linear import gains_from, noise_of, nominal_from, rom_from
from .problem import Problem

__all__ = ["Round", "check", "planning_cost", "round_attrs", "planned", "run_rounds", "predict_for", "summarize",
           "PLANNING", "PREDICT_RUNS", "MAX_ROUNDS", "BUDGET"]

PLANNING = ("optimize", "identify", "design")   # the stages a round reruns
PREDICT_RUNS = 4000     # surrogate runs per prediction (a standard error of 0.34 points at p = 0.95)
# evaluate's predictions for the other feedback controllers (an MPC's QPs on 4000 runs would
# cost more than its 1000 true runs)
OTHER_RUNS = 1000
MAX_ROUNDS = 6
BUDGET = 3.0            # the rounds and evaluate together, in model steps of one pipeline
_SEED_TAG = 21          # the prediction's noise: SeedSequence((optimize.seed, _SEED_TAG))
_TOL = 0.01             # the smallest change of offset worth a round, as a share of the band


@dataclass(frozen=True)
class Round:
    """A round of the planning: its index, the offset its nominal is planned with, and the
    rounds before it."""

    index: int
    offset: float
    history: tuple[RoundRecord, ...] = ()
    shape: tuple[float, ...] | None = None   # per-state offsets on top (cost.band_offsets: per_state)

    def attrs(self, stage: str) -> dict:
        out = {"chance_round": int(self.index), "planning_offset": float(self.offset)}
        if self.shape is not None:
            out["planning_shape_max"] = float(np.abs(np.asarray(self.shape)).max())
        if stage == "optimize":
            out["chance_history"] = json.dumps([asdict(r) for r in self.history], allow_nan=False)
        return out


def round_attrs(problem: Problem, stage: str) -> dict:
    """The attributes by which ``stage``'s artifact records its round ({} outside the rounds)."""
    return {} if problem.round is None else problem.round.attrs(stage)


def planning_cost(problem: Problem) -> TaskCost:
    """The cost optimize plans with: the task's, its target moved by the round's offset."""
    if problem.round is None or (problem.round.offset == 0.0 and problem.round.shape is None):
        return problem.cost
    target = problem.cost.target + problem.round.offset
    if problem.round.shape is not None:
        target = target + np.asarray(problem.round.shape, float)
    return replace(problem.cost, target=target)


def check(cfg: Config, problem: Problem) -> None:
    """``cost.band_probability`` needs a band to hold and the field to predict it on."""
    if cfg.cost.band_probability is None:
        return
    if problem.cost.band is None:
        raise ConfigError("cost.band_probability: the task has no band to hold with that probability; "
                          "set cost.band (or drop band_probability)")
    if cfg.identify.performance_outputs is None:
        raise ConfigError("cost.band_probability: the prediction rebuilds the field from the ROM's performance "
                          "outputs, which needs identify.performance_outputs (e.g. {kind: pod, modes: 10})")


def prediction_seed(cfg: Config) -> tuple[int, int]:
    return (int(cfg.optimize.seed), _SEED_TAG)


def predict_for(cfg: Config, problem: Problem, controller, nominal, rom, bounds,
                runs: int = PREDICT_RUNS) -> Prediction:
    """The prediction for one controller on the ROM (a copy of it: the original is not touched)."""
    return predict(rom, copy.deepcopy(controller), nominal, problem.cost, noise_of(problem), bounds,
                   runs, prediction_seed(cfg))


def planned(run_dir: Path) -> bool:
    """Whether the planning artifacts in ``run_dir`` come from one round of the rounds."""
    rounds = set()
    for name in PLANNING:
        path = run_dir / STAGE[name].filename
        if not path.exists():
            return False
        try:
            rounds.add(read_header(path, STAGE[name].kind).attrs.get("chance_round"))
        except Exception:  # a damaged file: the rounds remake it
            return False
    return len(rounds) == 1 and None not in rounds


def _evaluate_steps(cfg: Config, problem: Problem) -> int:
    """Model steps evaluate will take: a rollout per run, step and controller, and the oracle's
    linearization (2 (n_x + n_u) per step)."""
    from ..numerics.control.controllers import CONTROLLERS

    m, N = problem.model, problem.N
    steps = cfg.evaluate.runs * N * len(cfg.evaluate.controllers)
    steps += sum(2 * (m.n_x + m.n_u) * N for c in cfg.evaluate.controllers if CONTROLLERS[c].full_order)
    return steps


def run_rounds(cfg: Config, run_dir: Path, progress: Progress, force: bool, problem: Problem, executor,
               stage_module) -> tuple[list, str]:
    """The rounds; returns the stages' results (every round's) and the rounds' summary text."""
    from .evaluate import saturation_bounds

    p = float(cfg.cost.band_probability)
    bounds = saturation_bounds(cfg, problem)
    tol = _TOL * problem.cost.band
    aim = required(p, PREDICT_RUNS)     # p and the margin for the prediction's own noise
    history: list[RoundRecord] = []
    results = []
    kept: dict[str, bytes] = {}
    offset = 0.0
    shape = None
    per_state = cfg.cost.band_offsets == "per_state"
    evaluate = _evaluate_steps(cfg, problem)
    budget = one = None
    lines = []
    for i in range(MAX_ROUNDS):
        stage_problem = replace(problem, round=Round(i, offset, tuple(history),
                                                     None if shape is None else tuple(map(float, shape))))
        for name in PLANNING:
            results.append(stage_module(name).run(cfg, run_dir, progress=progress, force=force,
                                                  problem=stage_problem, executor=executor))
        steps = sum(int(read_header(run_dir / STAGE[n].filename, STAGE[n].kind).attrs.get("model_steps", 0))
                    for n in PLANNING)
        nom = nominal_from(read_artifact(run_dir / STAGE["optimize"].filename, "nominal"), problem, states=True)
        rom = rom_from(read_artifact(run_dir / STAGE["identify"].filename, "rom"), problem)
        gains = gains_from(read_artifact(run_dir / STAGE["design"].filename, "gains"), rom)
        ctrl = LQGController(rom.A, rom.B, rom.C, gains.L, gains.K, gains.L_u)
        pred = predict_for(cfg, problem, ctrl, nom, rom, bounds)
        rec = RoundRecord(offset, pred.in_band_fraction, pred.expected_cost,
                          meets(pred.in_band_fraction, p, pred.cost.size), steps)
        history.append(rec)
        line = (f"round {i}: planning offset {offset:+.4g}: predicted in band {rec.probability:.1%}, expected cost "
                f"{rec.cost:.5g}, {steps:,} model steps" + (" (meets p)" if rec.meets else ""))
        lines.append(line)
        progress.note(f"soc run: band_probability {line}")
        if best_round(history) == i:
            kept = {n: (run_dir / STAGE[n].filename).read_bytes() for n in PLANNING}
        if one is None:
            one = steps + evaluate
            budget = BUDGET * one
        spent = sum(r.model_steps for r in history)
        if spent + steps + evaluate > budget:
            break
        nxt = propose(history, pred, aim, tol)
        if nxt is None:
            break
        offset = nxt
        if per_state:
            shape = reshape(shape, pred)
    b = best_round(history)
    if b != len(history) - 1:
        for n, data in kept.items():    # upstream files first: each one's sha matches what its successor recorded
            publication = Publication(run_dir, n)   # as run_stage publishes it: the manifest follows
            publication.add(STAGE[n].filename, data)
            publication.publish()
    best = history[b]
    spent = sum(r.model_steps for r in history)
    text = ("band_probability: " + "; ".join(lines) + f"\n  kept round {b} (planning offset {best.offset:+.4g}); "
            f"rounds {spent:,} model steps + evaluate ~{evaluate:,} = {(spent + evaluate) / one:.2f}x one pipeline's")
    if not best.meets:
        warning = out_of_reach(p, best)
        progress.note(f"soc run: warning: {warning}")
        text += "\n  warning: " + warning
    return results, text


def out_of_reach(p: float, best: RoundRecord) -> str:
    return (f"cost.band_probability {p:g} is out of reach: the best plan is predicted in band in "
            f"{best.probability:.1%} of runs at expected cost {best.cost:.5g} (planning offset {best.offset:+.4g}); "
            f"the pipeline goes on with it")


def summarize(cfg: Config, summary: dict, predicted: dict[str, Prediction | None], nominal_attrs) -> dict:
    """summary.json with each feedback controller's ``predicted_in_band_fraction`` (null for one
    that cannot run on the ROM) and the rounds' record, ``band_probability``."""
    from .evaluate import strict_json

    p = float(cfg.cost.band_probability)
    for name, pred in predicted.items():
        summary["controllers"][name]["predicted_in_band_fraction"] = None if pred is None else pred.in_band_fraction
        summary["controllers"][name]["predicted_expected_cost"] = None if pred is None else pred.expected_cost
        summary["controllers"][name]["prediction_runs"] = None if pred is None else int(pred.cost.size)
    history = json.loads(nominal_attrs.get("chance_history", "[]"))
    first = next((n for n, pr in predicted.items() if pr is not None), None)
    record = {
        "p": p,
        "round": nominal_attrs.get("chance_round"),
        "planning_offset": nominal_attrs.get("planning_offset"),
        "predicted_by": first,
        "predicted_in_band_fraction": None if first is None else predicted[first].in_band_fraction,
        "predicted_expected_cost": None if first is None else predicted[first].expected_cost,
        "rounds_before": history,
    }
    record["required"] = None if first is None else required(p, int(predicted[first].cost.size))
    record["met"] = None if first is None else meets(record["predicted_in_band_fraction"], p,
                                                    int(predicted[first].cost.size))
    summary["band_probability"] = record
    if record["met"] is False:
        best = RoundRecord(float(record["planning_offset"] or 0.0), record["predicted_in_band_fraction"],
                           record["predicted_expected_cost"], False)
        summary.setdefault("warnings", []).append(f"rounds: {out_of_reach(p, best)}")
    return strict_json(summary)
