"""How the viewer solves: `ViewSolution` (what it shows for one target), `TargetSolving` (a
target's problem, its solve and the learned seed beside it, and the collision fields of a
configuration) and `SolveThread` (drags queue their latest target; one thread solves them in
turn)."""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from ikml.problem import IKProblem
from ikml.robot import Robot
from ikml.solvers import Solver
from ikml.view.scene import body_clearances

__all__ = ["SolveThread", "TargetSolving", "ViewSolution"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ViewSolution:
    """What the viewer shows for one target.

    Attributes:
        target_m: (3,) target position [m]. target_wxyz: (4,) orientation for full-pose targets.
        q: (n,) shown joint vector [rad]. seed_q: (n,) the learned seed [rad], or None.
        err_mm / rot_err_deg: error of q [mm] / [deg] (rotation for full-pose targets only).
        seed_err_mm: position error of the seed [mm], or None.
        success: error within tolerance and q within the limits.
        iterations / time_s: of the solve (0 for joints set by hand).
        serial: increases with every update (a drag that has been solved has a higher serial).
        min_distance_m: with a collision scene (``world=`` / ``self_collision=``), the smallest
            signed distance of q [m] to the world and between its checked links; else None.
        collision_free: with a scene, whether that is >= the margin (success needs it).
        colliding: with a scene, the bodies (URDF link names) closer than the margin to the
            world or to a body they are checked against, drawn red; else ().
    """

    target_m: np.ndarray
    target_wxyz: np.ndarray | None
    q: np.ndarray
    seed_q: np.ndarray | None
    err_mm: float
    rot_err_deg: float | None
    seed_err_mm: float | None
    success: bool
    iterations: int
    time_s: float
    serial: int
    min_distance_m: float | None = None
    collision_free: bool | None = None
    colliding: tuple[str, ...] = ()


class TargetSolving:
    """One robot's targets solved by one solver, as the viewer shows them.

    Args:
        robot: the arm. solver: any `Solver`; a `Pipeline`'s first stage (``seed_stage``) is
            solved again beside it for the learned seed it refined.
        tol_mm, rot_tol_deg: success thresholds.
        seed: the generator's seed; every solve restarts from it (same target, same answer).
        scene: the collision scene (`ikml.collision.pack.collision_scene`), or None.
    """

    def __init__(
        self,
        robot: Robot,
        solver: Solver,
        tol_mm: float,
        rot_tol_deg: float,
        seed: int,
        scene=None,
    ) -> None:
        self.robot, self.solver, self.scene = robot, solver, scene
        self.tol_mm, self.rot_tol_deg, self.seed = float(tol_mm), float(rot_tol_deg), int(seed)
        stages = getattr(solver, "stages", None)
        self.seed_stage: Solver | None = stages[0] if stages and len(stages) > 1 else None

    def targets(self, position: np.ndarray, wxyz: np.ndarray, full_pose: bool) -> torch.Tensor:
        """(1, 3) the position [m], or (1, 4, 4) the pose with orientation ``wxyz`` (4,)."""
        if not full_pose:
            return torch.as_tensor(position, dtype=torch.float64)[None]
        from viser.transforms import SO3

        pose = np.eye(4)
        pose[:3, :3] = SO3(np.asarray(wxyz, dtype=np.float64)).as_matrix()
        pose[:3, 3] = position
        return torch.as_tensor(pose, dtype=torch.float64)[None]

    def _generator(self) -> torch.Generator:
        return torch.Generator().manual_seed(self.seed)

    def warm_up(self, position: np.ndarray, full_pose: bool) -> None:
        """Solve once, unshown: first calls load checkpoints and warm caches, which must stay
        out of the time on screen."""
        targets = self.targets(position, np.array([1.0, 0, 0, 0]), full_pose)
        self.solver.solve(IKProblem(self.robot, targets, scene=self.scene),
                          generator=self._generator())  # fmt: skip

    def solve(
        self,
        position: np.ndarray,
        wxyz: np.ndarray,
        full_pose: bool,
        warm_q: np.ndarray | None,
        next_serial: Callable[[], int],
    ) -> ViewSolution:
        """Solve the target at ``position`` (3,) [m] (orientation ``wxyz`` (4,) when
        ``full_pose``), seeded with ``warm_q`` (n,) [rad] when given; the solution gets
        ``next_serial()`` once it is solved."""
        problem = IKProblem(
            self.robot,
            self.targets(position, wxyz, full_pose),
            tol_mm=self.tol_mm,
            rot_tol_deg=self.rot_tol_deg,
            scene=self.scene,
        )
        seeds = None if warm_q is None else torch.as_tensor(warm_q, dtype=torch.float64)[None, None]
        res = self.solver.solve(problem, seeds, generator=self._generator())
        seed_q = seed_err = None
        if self.seed_stage is not None:
            # the same call the pipeline made first: its output is the seed it refined
            first = self.seed_stage.solve(problem, seeds, generator=self._generator())
            seed_q = first.q[0].detach().double().numpy()
            seed_err = float(first.err_mm[0])
        q = res.q[0].detach().double().numpy()
        clear = self.clearance(q)
        if clear and res.min_distance_m is not None:  # the solver's own judgement
            clear["min_distance_m"] = float(res.min_distance_m[0])
            clear["collision_free"] = bool(res.collision_free[0])
        return ViewSolution(
            target_m=position.copy(),
            target_wxyz=np.asarray(wxyz, dtype=np.float64) if full_pose else None,
            q=q,
            seed_q=seed_q,
            err_mm=float(res.err_mm[0]),
            rot_err_deg=None if res.rot_err_deg is None else float(res.rot_err_deg[0]),
            seed_err_mm=seed_err,
            success=bool(res.success[0]),
            iterations=int(res.iterations[0]),
            time_s=float(res.time_s),
            serial=next_serial(),
            **clear,
        )

    def clearance(self, q: np.ndarray) -> dict:
        """The collision fields of a `ViewSolution` at q (n,) [rad]: {} without a scene."""
        if self.scene is None:
            return {}
        per_body, _, _ = body_clearances(self.scene, q)
        margin = self.scene.margin_m
        low = float(per_body.min()) if len(per_body) else math.inf
        colliding = tuple(b.name for b, d in zip(self.scene.bodies, per_body) if d < margin)
        return {"min_distance_m": low, "collision_free": low >= margin, "colliding": colliding}

    def reached(self, sol: ViewSolution) -> bool:
        """The target is met (error within the tolerances, q within the limits), collision-free
        or not."""
        if sol.success:
            return True
        if sol.collision_free is not False:
            return False  # no scene, or free: failed on the error or the limits
        q = torch.as_tensor(sol.q)[None]
        rot_ok = sol.rot_err_deg is None or sol.rot_err_deg <= self.rot_tol_deg
        return sol.err_mm <= self.tol_mm and rot_ok and bool(self.robot.within_limits(q)[0])


class SolveThread:
    """The viewer's solver thread: `request` queues a target, the thread hands the latest one
    to ``solve(position (3,), wxyz (4,))`` (requests arriving during a solve are merged into the
    next one), and an exception from it goes to ``on_error`` (logged; the thread keeps serving).
    """

    def __init__(
        self,
        solve: Callable[[np.ndarray, np.ndarray], object],
        on_error: Callable[[Exception], None],
    ) -> None:
        self._solve, self._on_error = solve, on_error
        self._cv = threading.Condition()
        self._pending: tuple[np.ndarray, np.ndarray] | None = None
        self._closed = False
        self._thread = threading.Thread(target=self._loop, name="ikml-view-solver", daemon=True)
        self._thread.start()

    @property
    def closed(self) -> bool:
        return self._closed

    def request(self, position: np.ndarray, wxyz: np.ndarray) -> None:
        """Queue a target (a drag); a target still queued is replaced."""
        with self._cv:
            self._pending = (position, wxyz)
            self._cv.notify()

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop the thread (after the solve in progress, if any)."""
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        self._thread.join(timeout=timeout_s)

    def _loop(self) -> None:
        while True:
            with self._cv:
                while self._pending is None and not self._closed:
                    self._cv.wait()
                if self._closed:
                    return
                position, wxyz = self._pending
                self._pending = None
            try:
                self._solve(position, wxyz)
            except Exception as exc:  # keep serving: the message goes on screen and to the log
                log.exception("solve failed")
                self._on_error(exc)
