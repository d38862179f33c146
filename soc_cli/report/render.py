"""Figures and the markdown report of a finished run (``figures/*.png``, ``report.md``).

Everything is read back from the run directory (nominal.h5, rom.h5, gains.h5, evaluation.h5,
summary.json), so a report can be re-rendered at any time without recomputing a stage. The
figures reproduce the paper's Fig. "Performance of the Proposed Approach" (Sec. IV: (a) the
nominal belief, (b) the optimal open-loop control, (c) identified vs experimental Markov
parameters, (d) the Monte Carlo mean against the nominal, (e)-(f) the error of one run at
0.4 L and 0.9 L with its 2 sigma bound) and add the Hankel singular values with the ROM order,
the success rate and expected cost of each controller, and for a 2-D model field maps of the
nominal, the Monte Carlo mean and its spread.

The package, by figure family: :mod:`.load` (the :class:`~.load.Run` read from the run
directory, labels and units from evaluation.h5), :mod:`.fig_nominal`, :mod:`.fig_identify`,
:mod:`.fig_evaluate`, :mod:`.fig_fields`, :mod:`.markdown` (report.md), :mod:`.canvas`
(matplotlib through ``Figure`` + ``FigureCanvasAgg`` only, atomic PNG writes).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

from ..artifacts import clean_temporaries, write_text_atomic
from .canvas import save_png
from .fig_evaluate import ERROR_FRACTIONS, error_at, error_state, in_band_fraction, mean_vs_nominal
from .fig_fields import field_mean, field_nominal, field_std
from .fig_slices import slices_deviation, slices_mean
from .fig_identify import hankel_singular_values, markov_comparison
from .fig_nominal import nominal_belief, nominal_control
from .load import Run, load_run
from .markdown import markdown

__all__ = ["render_report", "FIGURES", "error_state"]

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
    "hankel_singular_values": hankel_singular_values,
    "in_band_fraction": in_band_fraction,
}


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
        (e.g. no controller to compare) is left out, and an old copy of it removed.

    Raises
    ------
    ArtifactError
        An input file is missing, corrupt or of the wrong kind.
    """
    run_dir = Path(run_dir)
    run = load_run(run_dir)
    fig_dir = run_dir / "figures"
    fig_dir.mkdir(exist_ok=True)
    clean_temporaries(fig_dir)
    written: list[Path] = []
    captions: dict[str, str] = {}
    for name, build in FIGURES.items():
        path = fig_dir / f"{name}.png"
        made = build(run)
        if made is None:
            path.unlink(missing_ok=True)
            continue
        fig, caption = made
        written.append(save_png(fig, path))
        captions[name] = caption
    written.append(write_text_atomic(run_dir / "report.md", markdown(run, captions)))
    if progress is not None:
        progress.note(f"report: {len(captions)} figures -> {fig_dir}, {written[-1]}")
    return written
