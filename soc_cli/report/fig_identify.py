"""Identification: the paper's Fig. (c) identified against experimental Markov parameters, and
the Hankel singular values behind the ROM order with the order over time."""

from __future__ import annotations

import numpy as np
from matplotlib.ticker import MaxNLocator

from ..numerics.linear import rom_markov
from .canvas import new_figure
from .load import Run, finite_or_none

__all__ = ["markov_comparison", "hankel_singular_values"]


def _markov_channel(run: Run) -> tuple[int, int]:
    if run.n_y == run.n_u:
        return run.n_u // 2, run.n_u // 2
    return run.n_y // 2, run.n_u // 2


def markov_comparison(run: Run):
    h_exp = np.asarray(run.rom["markov"], float)
    h_rom = rom_markov(run.rom["A"], run.rom["B"], run.rom["C"])
    N = h_exp.shape[1]
    i, m = _markov_channel(run)
    j = np.arange(N)
    exp, rom = h_exp[N, :, i, m], h_rom[N, :, i, m]
    # With identify.max_lag the experiments stop max_lag steps after their impulse: lags
    # N - j - 1 beyond it are not measured (stored as zeros) and are left out of the comparison.
    max_lag = finite_or_none(run.rom.attrs.get("max_lag"))
    measured = j >= N - 1 - max_lag if max_lag is not None and max_lag >= 0 else np.ones(N, bool)
    norm = np.linalg.norm(exp[measured])
    channel_err = np.linalg.norm((rom - exp)[measured]) / norm if norm > 0 else float("nan")
    total_err = float(run.rom.attrs.get("markov_rel_error", float("nan")))
    fig, ax = new_figure(6.4, 4.0)
    ax.plot(j[measured], exp[measured], "o", ms=4, mfc="none", color="C3", label="experiment (impulse responses)")
    ax.plot(j, rom, "-", color="C0", lw=1.4, label=f"identified ROM (order {int(np.asarray(run.rom['order'])[N])})")
    ax.axhline(0, color="0.7", lw=0.6)
    ax.set(xlabel="impulse time step j", ylabel=f"h[N={N}, j]  ({run.output_names[i]} / {run.input_names[m]})",
           title=f"(c) Markov parameters at k = N: rel. error {channel_err:.2e} (channel), {total_err:.2e} (all)")
    ax.title.set_fontsize(9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return fig, (f"Markov parameters h_(N,j) of the channel {run.input_names[m]} -> {run.output_names[i]} at the "
                 f"last time step: impulse experiments (markers) against the identified ROM (line); "
                 f"relative error {channel_err:.2e} on this channel, {total_err:.2e} over all k, j and channels.")


def hankel_singular_values(run: Run):
    s = np.asarray(run.rom["singular_values"], float)
    order = np.asarray(run.rom["order"], int)
    rank_tol = finite_or_none(run.rom.attrs.get("rank_tol"))
    floor = finite_or_none(run.rom.attrs.get("roundoff_floor")) or 0.0
    live = np.flatnonzero(s[:, 0] > 0)
    fig, (ax, ax2) = new_figure(10.0, 4.0, ncols=2)
    if live.size:
        picks = live[np.unique(np.linspace(0, live.size - 1, min(4, live.size)).round().astype(int))]
        for n, k in enumerate(picks):
            norm = s[k] / s[k, 0]
            keep = norm > 0
            color = f"C{n}"
            ax.semilogy(np.flatnonzero(keep) + 1, norm[keep], ".-", color=color, lw=1,
                        label=f"k = {k} (t = {run.time[k]:g} s), order {order[k]}")
            threshold = max(rank_tol or 0.0, floor / s[k, 0])
            if threshold > 0:
                ax.axhline(threshold, color=color, ls=":", lw=1)
        if rank_tol is not None:
            ax.axhline(rank_tol, color="k", ls="--", lw=1, label=f"rank_tol = {rank_tol:g}")
    ax.set(xlabel="singular value index i", ylabel="σ_i / σ_1",
           title="Normalized Hankel singular values (dotted: threshold)")
    ax.title.set_fontsize(10)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3, which="both")
    ax2.step(run.time[: order.size], order, where="post", color="C0")
    ax2.set(xlabel="time [s]", ylabel="ROM order r_k", title=f"ROM order over time (max {order.max()})")
    ax2.set_ylim(bottom=0)
    ax2.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax2.grid(alpha=0.3)
    cut = f"rank_tol = {rank_tol:g}" if rank_tol is not None else "the rank tolerance"
    return fig, (f"Left: Hankel singular values at a few time steps, normalized by the largest, with the order "
                 f"selection threshold at that k (dotted: the larger of {cut} and the round-off floor "
                 f"{floor:.2g} divided by σ_1). "
                 f"Right: the ROM order in force at each time.")
