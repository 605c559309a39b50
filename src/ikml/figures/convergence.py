"""Average convergence graphs with SD bands (the figures after the paper's Table 5)."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from ikml.figures.canvas import new_figure

__all__ = ["plot_convergence", "plot_convergence_grid"]


def plot_convergence(curves: Mapping[str, Mapping[str, list]], title: str | None = None):
    """One line per method: mean best-so-far error per iteration [mm], ±1 SD band, log scale.

    Args:
        curves: method name -> `ikml.tables.table5.convergence_curve` output.

    Returns:
        a matplotlib Figure (Agg canvas; pyplot is not touched).
    """
    fig = new_figure((6.4, 4.0))
    ax = fig.add_subplot()
    for name, curve in curves.items():
        it = np.asarray(curve["iteration"])
        mean = np.asarray(curve["mean_mm"])
        sd = np.asarray(curve["sd_mm"])
        (line,) = ax.plot(it, np.maximum(mean, 1e-16), label=name)
        # a log axis cannot show mean - sd below zero: the band's floor is a tenth of the mean
        lo = np.maximum(mean - sd, np.maximum(mean, 1e-16) * 0.1)
        ax.fill_between(it, lo, np.maximum(mean + sd, 1e-16), color=line.get_color(), alpha=0.2)
    ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("best position error so far [mm]")
    ax.axhline(1.0, color="0.5", lw=0.8, ls="--")
    ax.set_title(title or "average convergence (successful targets, ±1 SD)")
    ax.legend(fontsize="small")
    return fig


def plot_convergence_grid(curves: Mapping[str, Mapping[str, list]], cols: int = 4):
    """One small panel per method (as the figures after the paper's Table 5): mean best-so-far
    error per iteration [mm] over the successful targets, ±1 SD band, log scale, 1 mm line."""
    names = sorted(curves)
    cols = max(1, min(cols, len(names)))  # no empty columns: the shared labels centre on the panels
    rows = max(1, -(-len(names) // cols))
    fig = new_figure((3.2 * cols, 2.3 * rows))
    axes = fig.subplots(rows, cols, squeeze=False)
    for ax, name in zip(axes.flat, names):
        curve = curves[name]
        it = np.asarray(curve["iteration"])
        mean = np.maximum(np.asarray(curve["mean_mm"]), 1e-16)
        sd = np.asarray(curve["sd_mm"])
        ax.plot(it, mean, color="tab:blue", lw=1.2)
        ax.fill_between(
            it, np.maximum(mean - sd, mean * 0.1), mean + sd, color="tab:blue", alpha=0.2
        )
        ax.axhline(1.0, color="0.5", lw=0.7, ls="--")
        ax.set_yscale("log")
        ax.set_title(name, fontsize="small")
        ax.tick_params(labelsize="x-small")
    for ax in list(axes.flat)[len(names) :]:
        ax.set_visible(False)
    fig.supxlabel("iteration", fontsize="small")
    fig.supylabel("best error so far [mm]", fontsize="small")
    return fig
