"""The section III.A tuning graphs: time in green, best fitness in blue, against a parameter."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from ikml.figures.canvas import new_figure

__all__ = ["plot_tuning"]


def plot_tuning(name: str, rows: Sequence[dict[str, Any]]):
    """One sweep's graph against its first swept parameter; a second swept parameter gives one
    line per value. None when nothing was swept.

    Args:
        name: the sweep (``ga_pop_mutation``), for the title.
        rows: `ikml.report.tuning_table` rows ``{params, best_fitness_mm, time_s, runs}``.
    """
    keys = sorted({k for r in rows for k in r["params"]})
    if not keys:
        return None
    x_key, line_key = keys[0], (keys[1] if len(keys) > 1 else None)
    fig = new_figure((6.0, 3.4))
    ax = fig.add_subplot()
    ax2 = ax.twinx()
    groups: dict[str, list] = {}
    for r in rows:
        groups.setdefault(r["params"].get(line_key, "") if line_key else "", []).append(r)
    for label, grp in sorted(groups.items()):
        grp = sorted(grp, key=lambda r: float(r["params"][x_key]))
        x = [float(r["params"][x_key]) for r in grp]
        tag = f"{line_key}={label}" if line_key else None
        ax.plot(x, [r["time_s"] for r in grp], "-o", color="tab:green", ms=3, alpha=0.8)
        ax2.plot(
            x,
            [r["best_fitness_mm"] for r in grp],
            "-s",
            color="tab:blue",
            ms=3,
            alpha=0.8,
            label=tag,
        )
    ax.set_xlabel(x_key)
    ax.set_ylabel("time [s] (mean of best 2)", color="tab:green")
    ax2.set_ylabel("best fitness [mm] (best of runs)", color="tab:blue")
    ax2.set_yscale("log")
    if line_key:
        ax2.legend(fontsize="x-small")
    ax.set_title(f"tuning: {name}")
    return fig
