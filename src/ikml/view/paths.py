"""The viewer's paths through its target: the waypoints (`path_targets`), their solve with the
viewer's own solver (`solve_view_path`, `ikml.solve_path`), what is drawn of them and the
playback along them (`ViewPath`, `play`)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ikml.trajectory import PathResult, solve_path
from ikml.view.solving import TargetSolving, ViewSolution

__all__ = [
    "PATH_BROKEN_RGB",
    "PATH_RGB",
    "PATH_SHAPES",
    "ViewPath",
    "path_targets",
    "play",
    "solve_view_path",
]

PATH_RGB = (40, 170, 70)  # a path step solved within the bound
PATH_BROKEN_RGB = (200, 30, 60)  # a failed waypoint or a flagged flip

#: the paths the viewer draws through its target: a circle in the world y-z plane that starts
#: and ends at the target, or a line along y swept out and back through it
PATH_SHAPES = ("circle", "line")


def path_targets(
    position_m, wxyz=None, shape: str = "circle", size_m: float = 0.1, n_waypoints: int = 60
) -> np.ndarray:
    """The waypoints of a path through a target, starting and ending at it.

    Args:
        position_m: (3,) the target [m].
        wxyz: (4,) its orientation (a quaternion, w first) for full-pose waypoints, or None.
        shape: ``"circle"`` (in the world y-z plane, radius ``size_m``, the target its lowest
            point) or ``"line"`` (along world y, ``size_m`` long, centred on the target, swept
            target -> +y end -> -y end -> target).
        size_m: the circle's radius or the line's length [m], > 0.
        n_waypoints: T >= 2.

    Returns:
        (T, 3) positions [m], or (T, 4, 4) poses with the target's orientation throughout.
    """
    if shape not in PATH_SHAPES:
        raise ValueError(f"path shape must be one of {list(PATH_SHAPES)}, got {shape!r}")
    if not (isinstance(size_m, int | float) and math.isfinite(size_m) and size_m > 0):
        raise ValueError(f"path size_m must be a finite number > 0 [m], got {size_m!r}")
    if isinstance(n_waypoints, bool) or int(n_waypoints) != n_waypoints or n_waypoints < 2:
        raise ValueError(f"path n_waypoints must be an integer >= 2, got {n_waypoints!r}")
    centre = np.asarray(position_m, dtype=np.float64).reshape(3)
    phase = np.linspace(0.0, 2 * math.pi, int(n_waypoints))
    offset = np.zeros((phase.shape[0], 3))
    if shape == "circle":
        offset[:, 1] = size_m * np.sin(phase)
        offset[:, 2] = size_m * (1 - np.cos(phase))
    else:
        offset[:, 1] = 0.5 * size_m * np.sin(phase)
    points = centre + offset
    if wxyz is None:
        return points
    from viser.transforms import SO3

    poses = np.broadcast_to(np.eye(4), (points.shape[0], 4, 4)).copy()
    poses[:, :3, :3] = SO3(np.asarray(wxyz, dtype=np.float64).reshape(4)).as_matrix()
    poses[:, :3, 3] = points
    return poses


def solve_view_path(
    method: Any,
    solving: TargetSolving,
    targets: np.ndarray,
    q0: np.ndarray,
    max_step_rad: float,
    collision: dict,
) -> PathResult:
    """`ikml.solve_path` along ``targets`` (T, 3) or (T, 4, 4) from q0 (n,) [rad], with the
    robot, tolerances and seed of the viewer's ``solving``.

    Args:
        method: a built `Solver` (the viewer's own, with every option it was built with) or a
            method name, as `ikml.solve_path` takes it.
        collision: ``world``, ``self_collision`` and ``collision_margin_m`` for solve_path, or
            {} without a collision scene.
    """
    return solve_path(
        targets,
        q0,
        method=method,
        robot=solving.robot,
        max_step_rad=max_step_rad,
        tol_mm=solving.tol_mm,
        rot_tol_deg=solving.rot_tol_deg,
        seed=solving.seed,
        **collision,
    )


@dataclass(frozen=True)
class ViewPath:
    """A solved path through the target as the viewer draws and replays it.

    Attributes:
        shape: one of `PATH_SHAPES`.
        result: the `ikml.trajectory.PathResult` (q (T, n) [rad], success (T,), flips (T - 1,),
            step_rad (T - 1,), err_mm (T,), rot_err_deg (T,) or None).
        points_m: (T, 3) the waypoints' positions [m].
    """

    shape: str
    result: PathResult
    points_m: np.ndarray

    @property
    def n_waypoints(self) -> int:
        return int(self.points_m.shape[0])

    def segments(self) -> np.ndarray:
        """(T - 1, 2, 3) [m] the line from each waypoint to the next."""
        return np.stack([self.points_m[:-1], self.points_m[1:]], axis=1)

    def colors(self) -> np.ndarray:
        """(T - 1, 2, 3) uint8 per segment: `PATH_RGB` where both its waypoints are solved and
        the step is not flagged, else `PATH_BROKEN_RGB`."""
        res = self.result
        good = res.success[1:] & res.success[:-1] & ~res.flips  # (T - 1,) per step
        colors = np.where(good.numpy()[:, None, None], PATH_RGB, PATH_BROKEN_RGB)
        return np.broadcast_to(colors, (self.n_waypoints - 1, 2, 3)).astype(np.uint8)

    def summary(self) -> str:
        """The panel's line: waypoints solved, flips, largest step, time."""
        res = self.result
        return (
            f"{self.shape}: {int(res.success.sum())}/{self.n_waypoints} waypoints solved, "
            f"{int(res.flips.sum())} flips, largest step {float(res.step_rad.max()):.3f} rad, "
            f"{1000 * res.time_s:.1f} ms"
        )

    def waypoint(
        self,
        k: int,
        target_wxyz: np.ndarray | None,
        serial: int,
        clearance: Callable[[np.ndarray], dict],
    ) -> tuple[ViewSolution, str]:
        """The solution shown at waypoint ``k`` and its status note; ``clearance(q)`` gives its
        collision fields (`TargetSolving.clearance`)."""
        res = self.result
        q = res.q[k].detach().double().numpy()
        sol = ViewSolution(
            target_m=self.points_m[k].copy(),
            target_wxyz=target_wxyz,
            q=q,
            seed_q=None,
            err_mm=float(res.err_mm[k]),
            rot_err_deg=None if res.rot_err_deg is None else float(res.rot_err_deg[k]),
            seed_err_mm=None,
            success=bool(res.success[k]),
            iterations=0,
            time_s=0.0,
            serial=serial,
            **clearance(q),
        )
        flip = k > 0 and bool(res.flips[k - 1])
        note = f"path waypoint {k + 1}/{res.q.shape[0]}" + (" · flip flagged" if flip else "")
        return sol, note


def play(
    n_waypoints: int,
    show: Callable[[int], None],
    stopped: Callable[[], bool],
    fps: float,
) -> int:
    """Call ``show(k)`` for waypoints k = 0 .. T - 1, ``fps`` a second (blocking), until
    ``stopped()``; returns the waypoints shown."""
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a finite number > 0, got {fps!r}")
    shown = 0
    for k in range(n_waypoints):
        if stopped():
            break
        show(k)
        shown += 1
        time.sleep(1.0 / fps)
    return shown
