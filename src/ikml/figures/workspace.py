"""Workspace figures: the task space (paper Fig. 2) and uniform vs non-uniform sampling (Fig. 3).

Drawn on `ikml.figures.canvas` figures (no pyplot state), written atomically (temp file + rename).
Positions are in metres, as everywhere in code.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ikml.figures.canvas import new_figure, save_png
from ikml.robot import Robot

__all__ = ["plot_sampling", "plot_task_space"]


def _np(x: Tensor) -> np.ndarray:
    return x.detach().to("cpu", torch.float64).numpy()


def _circle(ax, centre: tuple[float, float], radius: float, **kw) -> None:
    t = np.linspace(0.0, 2.0 * math.pi, 241)
    ax.plot(centre[0] + radius * np.cos(t), centre[1] + radius * np.sin(t), **kw)


def plot_task_space(
    robot: Robot, pos_m: Tensor, path: str | Path, reachable_m: Tensor | None = None
) -> Path:
    """Paper Fig. 2: dataset positions inside the workspace sphere, in 3-D and two projections.

    Args:
        robot: the arm (sphere centre ``shoulder_m``, radius ``reach_m``).
        pos_m: (N, 3) [m] positions to scatter (a subsample of the dataset).
        path: the PNG to write.
        reachable_m: optional (K, 3) [m] targets of a sampler, overlaid in the projections.

    Returns:
        The written path.
    """
    p = _np(pos_m)
    c = _np(robot.shoulder_m)
    r_m = robot.reach_m
    dist = np.linalg.norm(p - c, axis=1) / r_m
    fig = new_figure((15, 5.2))
    ax3 = fig.add_subplot(1, 3, 1, projection="3d")
    sc = ax3.scatter(
        p[:, 0],
        p[:, 1],
        p[:, 2],
        c=dist,
        s=2,
        cmap="viridis",
        vmin=0,
        vmax=1,
        alpha=0.6,
        linewidths=0,
    )
    u, v = np.mgrid[0 : 2 * np.pi : 25j, 0 : np.pi : 13j]
    ax3.plot_wireframe(
        c[0] + r_m * np.cos(u) * np.sin(v),
        c[1] + r_m * np.sin(u) * np.sin(v),
        c[2] + r_m * np.cos(v),
        color="0.6",
        linewidth=0.4,
        alpha=0.5,
    )
    ax3.set(xlabel="x [m]", ylabel="y [m]", zlabel="z [m]", title="dataset positions, 3-D")
    ax3.set_box_aspect((1, 1, 1))
    fig.colorbar(sc, ax=ax3, shrink=0.6, label="distance from shoulder / R")

    clouds = [(p, "tab:blue", f"dataset ({len(p)} shown)")]
    if reachable_m is not None:
        rq = _np(reachable_m)
        clouds.append((rq, "tab:orange", f"reachable sampler ({len(rq)})"))
    for k, (i, j, name) in enumerate(((0, 2, "side view (x-z)"), (0, 1, "top view (x-y)"))):
        ax = fig.add_subplot(1, 3, k + 2)
        for pts, color, label in clouds:
            ax.scatter(pts[:, i], pts[:, j], s=1, c=color, alpha=0.35, linewidths=0, label=label)
        _circle(ax, (c[i], c[j]), r_m, color="k", linewidth=1.0, label=f"sphere R = {r_m:.3f} m")
        ax.plot([c[i]], [c[j]], "r+", markersize=10, label="shoulder")
        ax.set(xlabel="xyz"[i] + " [m]", ylabel="xyz"[j] + " [m]", title=name, aspect="equal")
        if k == 0:
            leg = ax.legend(loc="upper left", fontsize=7, framealpha=0.85)
            for handle in leg.legend_handles:
                if hasattr(handle, "set_sizes"):  # enlarge the 1-px scatter swatches only
                    handle.set_sizes([20.0])
                    handle.set_alpha(1.0)
    fig.suptitle(
        f"Task space of {robot.name}: sphere centred at "
        f"({c[0]:.3f}, {c[1]:.3f}, {c[2]:.3f}) m, radius {r_m:.3f} m"
    )
    return save_png(fig, path)


# r = R·U^e gives P(r/R <= x) = x^(1/e), so x = r/R has the density x^(1/e - 1) / e
def _radial_pdf(exponent: float, x: np.ndarray) -> np.ndarray:
    return x ** (1.0 / exponent - 1.0) / exponent


def plot_sampling(
    robot: Robot,
    samples_m: Mapping[str, tuple[Tensor, float | None]],
    path: str | Path,
) -> Path:
    """Paper Fig. 3: uniform vs non-uniform target sampling in the workspace sphere.

    Top row: histogram of r / R per sampler against its theoretical density (uniform in volume is
    3x^2). Bottom row: a thin slab |y - y_c| < 0.1 R of each sample seen from the side, where the
    point density is the volume density.

    Args:
        robot: the arm.
        samples_m: label -> ((N, 3) [m] targets, radius exponent e of r = R·U^e or None).
        path: the PNG to write.

    Returns:
        The written path.
    """
    c = _np(robot.shoulder_m)
    r_m = robot.reach_m
    k = len(samples_m)
    fig = new_figure((4.6 * k, 8.6))
    axes = fig.subplots(2, k, squeeze=False)
    x = np.linspace(1e-3, 1.0, 200)
    for col, (label, (pts, exponent)) in enumerate(samples_m.items()):
        p = _np(pts)
        r = np.linalg.norm(p - c, axis=1) / r_m
        ax = axes[0, col]
        ax.hist(
            r,
            bins=40,
            range=(0.0, 1.0),
            density=True,
            color="tab:blue",
            alpha=0.6,
            label=f"{len(p)} samples",
        )
        ax.plot(x, _radial_pdf(1.0 / 3.0, x), "k--", linewidth=1.2, label="uniform: 3x²")
        if exponent is not None and abs(exponent - 1.0 / 3.0) > 1e-9:
            ax.plot(
                x, _radial_pdf(exponent, x), "r-", linewidth=1.2, label=f"r = R·U^{exponent:g}: pdf"
            )
        ax.set(xlabel="r / R", ylabel="density", title=label, xlim=(0, 1))
        ax.legend(fontsize=8)
        slab = np.abs(p[:, 1] - c[1]) < 0.1 * r_m
        ax = axes[1, col]
        ax.scatter(p[slab, 0], p[slab, 2], s=1.5, c="tab:blue", alpha=0.5, linewidths=0)
        _circle(ax, (c[0], c[2]), r_m, color="k", linewidth=1.0)
        ax.set(
            xlabel="x [m]",
            ylabel="z [m]",
            aspect="equal",
            title=f"slab |y - y_c| < 0.1 R ({int(slab.sum())} points)",
        )
    fig.suptitle(
        f"Target sampling in the workspace sphere of {robot.name} (R = {r_m:.3f} m): "
        "only r = R·U^(1/3) is uniform in volume"
    )
    return save_png(fig, path)
