"""Figures and the markdown report of a finished run (``figures/*.png``, ``report.md``).

Everything is read back from the run directory (nominal.h5, rom.h5, gains.h5, evaluation.h5,
summary.json), so a report can be re-rendered at any time without recomputing a stage. The
figures reproduce the paper's Fig. "Performance of the Proposed Approach" (Sec. IV: (a) the
nominal belief, (b) the optimal open-loop control, (c) identified vs experimental Markov
parameters, (d) the Monte Carlo mean against the nominal, (e)-(f) the error of one run at
0.4 L and 0.9 L with its 2 sigma bound) and add the Hankel singular values with the ROM order,
the applied command against the nominal and the bounds, the success rate, the in-band share
over time and the expected cost of each controller, and for a 2-D model (on a grid or on
scattered nodes) field maps of the nominal, the Monte Carlo mean, its spread and the worst
deviation from the target, with the error at the worst point in place of (e)-(f).

The package, by figure family: :mod:`.load` (the :class:`~.load.Run` read from the run
directory, labels and units from evaluation.h5), :mod:`.fig_nominal`, :mod:`.fig_identify`,
:mod:`.fig_evaluate`, :mod:`.fig_fields`, :mod:`.markdown` (report.md), :mod:`.canvas`
(matplotlib through ``Figure`` + ``FigureCanvasAgg`` only, atomic PNG writes).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, Callable

from ..rundir import Publication, recover, writer_lock
from .canvas import png_bytes
from .fig_evaluate import (ERROR_FRACTIONS, applied_control, error_at, error_at_worst, error_state, in_band_fraction,
                           in_band_over_time, mean_vs_nominal)
from .fig_fields import field_mean, field_nominal, field_std, field_worst_deviation
from .fig_slices import slices_deviation, slices_mean
from .fig_identify import hankel_singular_values, markov_comparison
from .fig_nominal import nominal_belief, nominal_control
from .load import Run, load_run
from .markdown import markdown

__all__ = ["render_report", "render_files", "FIGURES", "REPORT_FILES", "error_state"]

# figures/<name>.png -> its builder: Run -> (Figure, caption), or None when the run lacks what
# the figure shows (a 1-D model has no field maps, a 2-D one no profile along a line). The
# order is the report's; the names are links users keep, so they do not change.
FIGURES: dict[str, Callable[[Run], Any]] = {
    "nominal_belief": nominal_belief,
    "field_nominal": field_nominal,
    "nominal_control": nominal_control,
    "markov_comparison": markov_comparison,
    "mean_vs_nominal": mean_vs_nominal,
    "field_mean": field_mean,
    "field_std": field_std,
    "slices_mean": slices_mean,            # a 3-D model: slices through the cube (fig_slices)
    "slices_deviation": slices_deviation,
    "error_at_0.4L": error_at(ERROR_FRACTIONS[0], "e"),
    "error_at_0.9L": error_at(ERROR_FRACTIONS[1], "f"),
    "error_at_worst": error_at_worst,
    "field_worst_deviation": field_worst_deviation,
    "applied_control": applied_control,
    "hankel_singular_values": hankel_singular_values,
    "in_band_fraction": in_band_fraction,
    "in_band_over_time": in_band_over_time,
}


# The files of a report: members of evaluate's set in the run directory (soc_cli.rundir).
REPORT_FILES: tuple[str, ...] = ("report.md", *(f"figures/{name}.png" for name in FIGURES))


def render_files(run: Run, progress=None) -> dict[str, bytes]:
    """``figures/*.png`` and ``report.md`` of ``run``, as bytes by their path in the run
    directory (figures first, report.md last). A figure that the run cannot show (e.g. no
    controller to compare) is left out."""
    files: dict[str, bytes] = {}
    captions: dict[str, str] = {}
    for name, build in FIGURES.items():
        made = build(run)
        if made is None:
            continue
        fig, caption = made
        files[f"figures/{name}.png"] = png_bytes(fig)
        captions[name] = caption
    files["report.md"] = markdown(run, captions).encode()
    if progress is not None:
        progress.note(f"report: {len(captions)} figures -> {run.run_dir / 'figures'}, {run.run_dir / 'report.md'}")
    return files


def _stderr(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def render_report(run_dir: str | Path, progress=None) -> list[Path]:
    """Write ``figures/*.png`` and ``report.md`` of a finished run.

    Parameters
    ----------
    run_dir : path of a run directory holding nominal.h5, rom.h5, gains.h5, evaluation.h5 and
        summary.json (nothing is recomputed: the report can be re-rendered at any time)
    progress : soc_cli.progress.Progress or None

    Returns
    -------
    list of Path
        The files written, figures first and report.md last. A figure that the run cannot show
        (e.g. no controller to compare) is left out, and an old copy of it removed. They are
        published as members of evaluate's set (with the run directory's writer lock held).

    Raises
    ------
    ArtifactError
        An input file is missing, corrupt, of the wrong kind, or not made from the others.
    """
    run_dir = Path(run_dir)
    note = progress.note if progress is not None else _stderr
    with writer_lock(run_dir, note=note):
        for line in recover(run_dir):
            note(line)
        run = load_run(run_dir)
        files = render_files(run, progress)
        publication = Publication(run_dir, "evaluate", keep=("evaluation.h5", "summary.json"),
                                  candidates=REPORT_FILES)
        try:
            for rel, data in files.items():
                publication.add(rel, data)
            publication.publish()
        except BaseException:
            publication.discard()
            raise
    return [run_dir / rel for rel in files]
