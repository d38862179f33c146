"""The pipeline's facts, in one table: which stage writes which artifact, what it holds, and
what feeds it.

Every other module asks this table: artifacts (schemas, datasets, shapes), config (which sections
a stage's freshness hash covers), the stages (upstream checks, preflight order), the command line
and the report. A new stage or dataset is one edit here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

__all__ = ["SCHEMA_VERSION", "Dataset", "Attribute", "StageFacts", "STAGES", "STAGE", "BY_KIND", "ancestors",
           "MODEL_SOURCES", "ModelSource", "model_source", "MODEL_KEYS", "DEFAULT_MODEL_SOURCE", "DEFAULT_MODEL",
           "SCORING_ONLY", "GUARDS", "SECTION_FILES", "EVALUATION_DATASETS", "EVALUATION_GROUP"]

SCHEMA_VERSION = 1

@dataclass(frozen=True)
class ModelSource:
    """One place a model can come from, named by one key of the ``model`` section.

    Attributes
    ----------
    key : the model section's key that names it (its value: a built-in's name, a factory
        string, a command line)
    means : what it is, for messages (``a simulator run by 'command'``)
    options : keys of the model section that only this source takes
    """

    key: str
    means: str
    options: tuple[str, ...] = ()


# Where a model comes from (models.build_model builds each; config.ModelSection validates the
# section with model_source). The one-source rule: at most one of these keys is given; none
# given is DEFAULT_MODEL_SOURCE with DEFAULT_MODEL.
MODEL_SOURCES: Mapping[str, ModelSource] = {
    "name": ModelSource("name", "a built-in model named by 'name'"),
    "factory": ModelSource("factory", "a Python callable named by 'factory'"),
    "command": ModelSource("command", "a simulator run by 'command'", options=("timeout_s",)),
}
DEFAULT_MODEL_SOURCE, DEFAULT_MODEL = "name", "heat1d"
# Every key of a model section: the sources, their options and the model's parameters.
MODEL_KEYS: tuple[str, ...] = (*MODEL_SOURCES, "params", *(o for s in MODEL_SOURCES.values() for o in s.options))


def model_source(section: Mapping[str, Any]) -> str:
    """The source a model section names, by the one-source rule (a key whose value is None
    counts as not given).

    Raises
    ------
    ValueError
        Two sources given, or an option of another source (the message names them).
    """
    given = [key for key in MODEL_SOURCES if section.get(key) is not None]
    if len(given) > 1:
        names = ", ".join(f"'{k}'" for k in list(MODEL_SOURCES)[:-1]) + f" or '{list(MODEL_SOURCES)[-1]}'"
        raise ValueError(f"give one of {names}, not {' and '.join(given)}")
    source = given[0] if given else DEFAULT_MODEL_SOURCE
    for other in MODEL_SOURCES.values():
        for option in other.options:
            if section.get(option) is not None and other.key != source:
                raise ValueError(f"'{option}' applies to {other.means} only")
    return source


# Config keys that only score runs (evaluate's success test, every state within target +/- band
# over the hold window): no stage but the scoring ones reads them (the planned nominal, the ROM
# and the gains do not depend on them), so a change to one makes only those stale. The stages'
# hashes still cover them (so that artifacts made before this table stay fresh); the freshness
# check compares the settings an artifact recorded without them (stages.common.staleness).
SCORING_ONLY: Mapping[str, tuple[str, ...]] = {"cost": ("band",)}

# Keys that change no number any stage computes: limits that refuse work before it starts. Like
# the scoring-only keys they stay in the hashes (earlier artifacts stay fresh) and are left out
# when the freshness check compares recorded settings, for every stage.
GUARDS: Mapping[str, tuple[str, ...]] = {"evaluate": ("oracle_max_states",)}

# Keys whose value may name a file beside the config (a string) whose contents are part of the
# section's settings: cost.performance_target's CSV/NPY table. The file's sha256 joins the
# section's hash for every stage the section feeds (config.section_hash) and is recorded in
# their artifacts (``task_sha256``), so an edit to the file makes them stale, naming it.
SECTION_FILES: Mapping[str, tuple[str, ...]] = {"cost": ("performance_target",)}


@dataclass(frozen=True)
class Dataset:
    """A required dataset: its ``dims`` attribute and its shape in symbols (``N1`` is N + 1)."""

    dims: str
    shape: tuple[str, ...]


@dataclass(frozen=True)
class Attribute:
    """A root attribute read by soc: its type (``number``, ``int``, ``bool``, ``str``, ``json``)
    and whether every artifact of the kind must have it (the others are checked when present)."""

    type: str
    required: bool = False


@dataclass(frozen=True)
class StageFacts:
    """One stage of the pipeline.

    Attributes
    ----------
    name : the stage and its command (``soc optimize``)
    kind : the artifact it writes (``nominal`` -> ``nominal.h5``, schema ``soc/nominal/1``)
    sections : config sections whose hash makes its artifact fresh or stale
    upstream : artifact kinds it reads (their file hashes are recorded in its artifact)
    datasets : required datasets, validated on every read
    attributes : root attributes soc reads, type-checked on every read (the required ones must be there)
    scores : whether it reads the keys of :data:`SCORING_ONLY` (the others ignore a change to them)
    optional : datasets some artifacts of the kind hold, validated like the required ones when
        present (rom.h5's ``markov_std`` from noisy experiments or recorded data)
    """

    name: str
    kind: str
    sections: tuple[str, ...]
    upstream: tuple[str, ...]
    datasets: Mapping[str, Dataset] = field(default_factory=dict)
    attributes: Mapping[str, Attribute] = field(default_factory=dict)
    scores: bool = False
    optional: Mapping[str, Dataset] = field(default_factory=dict)

    @property
    def filename(self) -> str:
        return f"{self.kind}.h5"

    @property
    def schema(self) -> str:
        return f"soc/{self.kind}/{SCHEMA_VERSION}"

    @property
    def command(self) -> str:
        return f"soc {self.name}"


STAGES: tuple[StageFacts, ...] = (
    StageFacts(
        "optimize", "nominal", ("model", "horizon", "noise", "cost", "optimize"), (),
        {
            "u": Dataset("time,input", ("N", "n_u")),
            "x": Dataset("time,state", ("N1", "n_x")),
            "y": Dataset("time,output", ("N1", "n_y")),
            "belief_mean": Dataset("time,state", ("N1", "n_x")),
            "belief_std": Dataset("time,state", ("N1", "n_x")),
            "cost_history": Dataset("iteration", ("I",)),
            "steps_history": Dataset("iteration", ("I",)),
        },
        {"cost": Attribute("number", True), "iterations": Attribute("int"), "converged": Attribute("bool"),
         "method": Attribute("str"), "message": Attribute("str"), "model_steps": Attribute("int"),
         "wall_time_s": Attribute("number"), "dt": Attribute("number"), "cost_resolved": Attribute("json")},
    ),
    StageFacts(
        "identify", "rom", ("model", "horizon", "identify"), ("nominal",),
        {
            "markov": Dataset("time,time,output,input", ("N1", "N", "n_y", "n_u")),
            "A": Dataset("time,rom,rom", ("N", "r", "r")),
            "B": Dataset("time,rom,input", ("N", "r", "n_u")),
            "C": Dataset("time,output,rom", ("N1", "n_y", "r")),
            "order": Dataset("time", ("N1",)),
            "singular_values": Dataset("time,index", ("N1", "s")),
        },
        {"markov_rel_error": Attribute("number", True), "p": Attribute("int"), "q": Attribute("int"),
         "impulse": Attribute("number"), "rank_tol": Attribute("number"), "roundoff_floor": Attribute("number"),
         "model_steps": Attribute("int"), "wall_time_s": Attribute("number"), "max_lag": Attribute("int"),
         "difference": Attribute("str")},
        # standard errors of markov (identify.experiments: random, or soc identify --data)
        optional={"markov_std": Dataset("time,time,output,input", ("N1", "N", "n_y", "n_u"))},
    ),
    StageFacts(
        "design", "gains", ("noise", "design"), ("rom",),
        {
            "L": Dataset("time,input,rom", ("N", "n_u", "r")),
            "K": Dataset("time,rom,output", ("N1", "r", "n_y")),
            "S": Dataset("time,rom,rom", ("N1", "r", "r")),
            "P": Dataset("time,rom,rom", ("N1", "r", "r")),
        },
        {"wall_time_s": Attribute("number"), "rom_order": Attribute("int")},
    ),
    # Evaluation groups are named after the controllers: checked by the evaluate stage.
    StageFacts("evaluate", "evaluation", ("noise", "cost", "design", "evaluate"), ("nominal", "rom", "gains"), {},
               {"runs": Attribute("int", True), "controllers": Attribute("json"), "controller_labels": Attribute("json"),
                "summary_json": Attribute("json"), "band": Attribute("number"), "hold_start": Attribute("number"),
                "dt": Attribute("number"), "model_steps": Attribute("int"), "wall_time_s": Attribute("number"),
                "grid_shape": Attribute("json"), "input_names": Attribute("json"), "output_names": Attribute("json")},
               scores=True),
)

# evaluation.h5's datasets beside the controllers' groups, and those of each group (named after
# its controller): each optional, checked when present like the required datasets above.
EVALUATION_DATASETS: Mapping[str, Dataset] = {
    "time": Dataset("time", ("N1",)),
    "target": Dataset("state", ("n_x",)),
}
EVALUATION_GROUP: Mapping[str, Dataset] = {
    **{name: Dataset("time,state", ("N1", "n_x"))
       for name in ("state_mean", "state_std", "error_mean", "error_std", "first_run_error")},
    **{name: Dataset("time,input", ("N", "n_u")) for name in ("control_mean", "control_std", "saturated")},
    "cost": Dataset("run", ("runs",)),
    "in_band": Dataset("run", ("runs",)),
}

STAGE: Mapping[str, StageFacts] = {s.name: s for s in STAGES}
BY_KIND: Mapping[str, StageFacts] = {s.kind: s for s in STAGES}


def ancestors(stage: str) -> list[StageFacts]:
    """Every stage whose artifact ``stage`` depends on, directly or not, in pipeline order."""
    needed: set[str] = set()
    todo = list(STAGE[stage].upstream)
    while todo:
        kind = todo.pop()
        if kind not in needed:
            needed.add(kind)
            todo.extend(BY_KIND[kind].upstream)
    return [s for s in STAGES if s.kind in needed]

