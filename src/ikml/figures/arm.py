"""The arm in a solved pose: a 3-D stick figure through its joint frames (paper Figs. 10-11)."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from ikml.figures.canvas import new_figure
from ikml.robot import Robot

__all__ = ["plot_arm"]


def plot_arm(robot: Robot, q: Tensor, target: Tensor, title: str):
    """The arm at q (n,) [rad] from its base through every joint to the flange, and the target
    it should reach: a position (3,) [m], a pose (4, 4) or a position + direction (6,) (its
    position is drawn). Returns a matplotlib Figure."""
    frames = robot.frames(q.reshape(1, -1).double())[0]  # (n + 1, 4, 4)
    pts = np.vstack([np.zeros(3), frames[:, :3, 3].numpy()])
    fig = new_figure((5.0, 5.0))
    ax = fig.add_subplot(projection="3d")
    ax.plot(pts[:, 0], pts[:, 1], pts[:, 2], "-o", color="tab:blue", lw=3, ms=4, label="arm")
    t = target.detach().to("cpu", torch.float64).numpy()
    t = t[:3, 3] if t.ndim == 2 else t[:3]
    ax.scatter([t[0]], [t[1]], [t[2]], color="tab:red", s=60, marker="x", label="target")
    reach = robot.reach_m + float(robot.shoulder_m[2].abs())
    for setter in (ax.set_xlim, ax.set_ylim, ax.set_zlim):
        setter(-reach, reach)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.set_title(title, fontsize="small")
    ax.legend(fontsize="small")
    return fig
