"""The viewer: `IKViewer`, a viser server showing one robot solved live by one solver, composed
of the server (`ikml.view.server`), its page (`ikml.view.gui`: the scene's drawings and the GUI
panel), the solving and its thread (`ikml.view.solving`) and the paths through the target
(`ikml.view.paths`)."""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
import torch

from ikml.extras import require
from ikml.problem import DEFAULT_ROT_TOL_DEG, DEFAULT_TOL_MM
from ikml.robot import Robot
from ikml.solvers import Solver
from ikml.view.gui import Drawings, Panel, build_drawings, build_panel
from ikml.view.paths import (
    PATH_BROKEN_RGB,
    PATH_RGB,
    PATH_SHAPES,
    ViewPath,
    path_targets,
    play,
    solve_view_path,
)
from ikml.view.scene import ARM_RGB, BASE_RGB, BEST_EFFORT_RGB, COLLISION_RGB, SEED_RGB
from ikml.view.server import check_host, frame_camera, start_server
from ikml.view.solving import SolveThread, TargetSolving, ViewSolution

# the colours and path helpers are re-exported: `ikml.view.app` was where they lived
__all__ = [
    "ARM_RGB",
    "BASE_RGB",
    "BEST_EFFORT_RGB",
    "COLLISION_RGB",
    "PATH_BROKEN_RGB",
    "PATH_RGB",
    "PATH_SHAPES",
    "SEED_RGB",
    "IKViewer",
    "ViewSolution",
    "check_host",
    "path_targets",
]

log = logging.getLogger(__name__)


class IKViewer:
    """A viser server showing live IK of one robot with one solver.

    Args:
        robot: the arm.
        solver: any `Solver`; a `Pipeline`'s first stage is drawn as the learned seed.
        host, port: where the server listens (port 0: a free port; see `port`).
        full_pose: start with full-pose targets (gizmo rotates too).
        warm_start: seed each solve with the previous solution (continuous motion while
            dragging; a pipeline's first stage ignores seeds anyway).
        tol_mm, rot_tol_deg: success thresholds.
        target_m: (3,) initial target [m]; None: the flange at a bent home configuration.
        workspace_m: (P, 3) points of the workspace cloud [m], or None.
        dataset_m: (M, 3) the dataset's reachable positions [m], or None; dataset_note says
            why it is missing (shown in the GUI).
        seed: the solver generator's seed (each solve restarts from it: same target, same answer).
        method_name: shown in the GUI.
        show_workspace, show_dataset: start with the point clouds shown.
        path_method: what `ikml.solve_path` solves paths with (its ``method``: a built `Solver`
            or a method name); None: ``solver`` itself, built options and all.
        world: obstacles (`ikml.collision.pack.as_world`: a `World`, a scene name of
            ``conf/world/``, a YAML path or a mapping), or None; drawn, and every solve and
            path keeps the arm clear of them.
        self_collision: also keep the arm's links apart.
        collision_margin_m: a solution is collision-free when every distance is >= this [m].

    The parts: ``server`` (viser's), ``drawings`` (`ikml.view.gui.Drawings`: the arm, the seed,
    the gizmo, the path line, the clouds, the obstacles), ``panel`` (`ikml.view.gui.Panel`: the
    GUI), ``solving`` (`ikml.view.solving.TargetSolving`) and a `SolveThread` that solves drags.

    With a world or self-collision, solves and paths get the collision scene
    (`ikml.collision.pack.collision_scene`); the status shows the solution's min distance and
    whether it is collision-free, links in collision are drawn red, and the "collision spheres"
    toggle (`show_collision_spheres`) shows the robot's spheres following the arm. Without
    either, nothing of it is built or computed.

    A path (`plan_path`: a circle or a line through the target, `PATH_SHAPES`) is solved
    waypoint to waypoint from the shown solution, drawn through the target (green where every
    step is solved within ``max_step_rad``, red at a failed waypoint or a flagged flip), and
    `replay` moves the arm along it.
    """

    def __init__(
        self,
        robot: Robot,
        solver: Solver,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        full_pose: bool = False,
        warm_start: bool = True,
        tol_mm: float = DEFAULT_TOL_MM,
        rot_tol_deg: float = DEFAULT_ROT_TOL_DEG,
        target_m: np.ndarray | None = None,
        workspace_m: np.ndarray | None = None,
        dataset_m: np.ndarray | None = None,
        dataset_note: str = "",
        seed: int = 0,
        method_name: str | None = None,
        show_workspace: bool = False,
        show_dataset: bool = False,
        path_method: str | Solver | None = None,
        world=None,
        self_collision: bool = False,
        collision_margin_m: float = 0.0,
    ) -> None:
        viser = require("viser", "view", "ikml.view")

        # the collision scene first: a bad world must not leave a server running
        self.world = self.scene = None
        self.self_collision = bool(self_collision)
        self.collision_margin_m = float(collision_margin_m)
        if world is not None or self_collision:
            from ikml.collision.pack import as_world, collision_scene

            self.world = as_world(world)
            self.scene = collision_scene(
                robot, robot, self.world, self_collision, collision_margin_m
            )

        self.robot, self.solver = robot, solver
        self.solving = TargetSolving(robot, solver, tol_mm, rot_tol_deg, seed, self.scene)
        self.path_method = path_method if path_method is not None else solver
        self.path = None  # the last planned ikml.trajectory.PathResult
        self._path: ViewPath | None = None
        self.full_pose, self.warm_start = bool(full_pose), bool(warm_start)
        self.method_name = method_name or getattr(solver, "name", type(solver).__name__)
        self._lock = threading.RLock()
        self._serial = 0
        self.solution: ViewSolution | None = None
        self.last_error: str | None = None
        self.drawings: Drawings | None = None
        self.panel: Panel | None = None

        self.server = start_server(viser, host, int(port))
        self.host = host
        self._thread = SolveThread(self._solve_and_show, self._solve_failed)
        try:
            q_home = self._home_q()
            seed_stage = self.solving.seed_stage
            self.drawings = build_drawings(
                self.server,
                robot,
                q_home,
                world=self.world,
                show_seed=seed_stage is not None,
                full_pose=self.full_pose,
                workspace_m=workspace_m,
                dataset_m=dataset_m,
            )
            frame_camera(self.server, robot)
            self.panel = build_panel(
                self.server.gui,
                robot,
                title=f"**ikml · {self.method_name}** on `{robot.name}`",
                seed_name=None if seed_stage is None else seed_stage.name,
                full_pose=self.full_pose,
                has_workspace=self.drawings.workspace_cloud is not None,
                has_dataset=dataset_m is not None,
                dataset_note=dataset_note,
                has_scene=self.scene is not None,
            )
            self._connect()
            self.show_workspace(show_workspace)
            self.show_dataset(show_dataset)
            start = (
                np.asarray(target_m, dtype=np.float64)
                if target_m is not None
                else robot.fk(torch.as_tensor(q_home)[None])[0].numpy()
            )
            self.solving.warm_up(start, self.full_pose)
            self.set_target(start)
        except BaseException:
            self.close()  # a missing checkpoint must not leave a server running
            raise

    # ------------------------------------------------------------------ public API
    @property
    def port(self) -> int:
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    def show_workspace(self, show: bool) -> None:
        """Show or hide the workspace point cloud (as its checkbox does)."""
        if self.drawings.workspace_cloud is not None:
            self.drawings.workspace_cloud.visible = bool(show)
            self.panel.show_workspace_gui.value = bool(show)

    def show_dataset(self, show: bool) -> None:
        """Show or hide the dataset's reachable set (as its checkbox does)."""
        if self.drawings.dataset_cloud is not None:
            self.drawings.dataset_cloud.visible = bool(show)
            self.panel.show_dataset_gui.value = bool(show)

    def show_collision_spheres(self, show: bool) -> None:
        """Show or hide the robot's collision spheres at the shown solution (as the "collision
        spheres" checkbox does; built the first time they are shown). Without a collision
        scene there are none: ValueError."""
        if self.scene is None:
            raise ValueError(
                "no collision scene: collision spheres need world= or self_collision=True"
            )
        with self._lock:
            if show:
                self.drawings.add_collision_spheres(self.server, self.scene)
            spheres = self.drawings.collision_spheres
            if spheres is not None:
                if show and self.solution is not None:
                    self.drawings.draw_spheres(self.scene, self.solution.q,
                                               self.solution.colliding)  # fmt: skip
                spheres.set_visible(bool(show))
            self.panel.show_spheres_gui.value = bool(show)

    def show_arm(self, show: bool) -> None:
        """Show or hide the solution and the seed drawings."""
        self.drawings.arm.set_visible(show)
        self.drawings.seed_arm.set_visible(
            show and self.solving.seed_stage is not None and bool(self.panel.show_seed_gui.value)
        )

    def set_target(self, position_m, wxyz=None) -> ViewSolution:
        """Move the gizmo to ``position_m`` (3,) [m] (and ``wxyz`` (4,)), solve, show, return."""
        position = np.asarray(position_m, dtype=np.float64).reshape(3)
        if not np.isfinite(position).all():
            raise ValueError(f"target must be 3 finite numbers [m], got {position.tolist()}")
        gizmo = self.drawings.gizmo
        if wxyz is not None:
            gizmo.wxyz = tuple(np.asarray(wxyz, dtype=np.float64).reshape(4))
        gizmo.position = tuple(position)
        return self._solve_and_show(position, np.array(gizmo.wxyz))

    def set_joints(self, q_rad) -> ViewSolution:
        """Show the arm at q (n,) [rad] (clamped into the limits); the target follows the flange."""
        q = self.robot.clamp(torch.as_tensor(np.asarray(q_rad, dtype=np.float64)))
        pose = self.robot.fk_pose(q[None])[0].numpy()
        from viser.transforms import SO3

        gizmo = self.drawings.gizmo
        with self._lock:
            gizmo.position = tuple(pose[:3, 3])
            if self.full_pose:
                gizmo.wxyz = tuple(SO3.from_matrix(pose[:3, :3]).wxyz)
            clear = self.solving.clearance(q.numpy())
            sol = ViewSolution(
                target_m=pose[:3, 3],
                target_wxyz=np.array(gizmo.wxyz) if self.full_pose else None,
                q=q.numpy(),
                seed_q=None,
                err_mm=0.0,
                rot_err_deg=0.0 if self.full_pose else None,
                seed_err_mm=None,
                success=clear.get("collision_free") is not False,
                iterations=0,
                time_s=0.0,
                serial=self._next_serial(),
                **clear,
            )
            self._show(sol, note="joints set by hand")
            return sol

    def plan_path(
        self,
        shape: str = "circle",
        size_m: float = 0.1,
        n_waypoints: int = 60,
        max_step_rad: float = 0.3,
    ):
        """Solve a path through the current target (`path_targets`) with ``path_method`` (by
        default the viewer's own solver), from the shown solution, and draw it; returns the
        `ikml.trajectory.PathResult` (q (T, n) [rad], success (T,), flips (T - 1,),
        step_rad (T - 1,)), also kept as ``path``."""
        gizmo = self.drawings.gizmo
        with self._lock:
            position = np.array(gizmo.position, dtype=np.float64)
            wxyz = np.array(gizmo.wxyz, dtype=np.float64) if self.full_pose else None
            targets = path_targets(position, wxyz, shape, size_m, n_waypoints)
            q0 = self.solution.q if self.solution is not None else self._home_q()
            collision = {}
            if self.scene is not None:
                collision = {
                    "world": self.world,
                    "self_collision": self.self_collision,
                    "collision_margin_m": self.collision_margin_m,
                }
            res = solve_view_path(
                self.path_method, self.solving, targets, q0, max_step_rad, collision
            )
            path = ViewPath(shape, res, targets[:, :3, 3] if targets.ndim == 3 else targets)
            line = self.drawings.path_line
            line.points = path.segments()
            line.colors = path.colors()
            line.visible = True
            self.path, self._path = res, path
            self.panel.path_md.content = path.summary()
            return res

    def replay(self, fps: float = 30.0) -> int:
        """Move the arm along the last planned path, ``fps`` waypoints a second (blocking);
        returns the waypoints shown (fewer when the viewer closes meanwhile)."""
        if self._path is None:
            raise ValueError("no path to replay: plan_path first")
        path = self._path

        def show(k: int) -> None:
            with self._lock:
                wxyz = np.array(self.drawings.gizmo.wxyz) if self.full_pose else None
                sol, note = path.waypoint(k, wxyz, self._next_serial(), self.solving.clearance)
                self._show(sol, note=note)

        return play(path.n_waypoints, show, lambda: self._thread.closed, fps)

    def wait_for(self, serial: int, timeout_s: float = 30.0) -> ViewSolution:
        """Block until a solution with a serial above ``serial`` is shown (a drag was solved)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            sol = self.solution
            if sol is not None and sol.serial > serial:
                return sol
            time.sleep(0.01)
        raise TimeoutError(f"no solution after serial {serial} within {timeout_s} s")

    def close(self) -> None:
        self._thread.close()
        self.server.stop()

    def __enter__(self) -> IKViewer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ internals
    def _home_q(self) -> np.ndarray:
        """A bent configuration inside the limits: a readable first picture."""
        lim = self.robot.limits.numpy()
        mid, half = lim.mean(axis=1), (lim[:, 1] - lim[:, 0]) / 2
        pattern = np.array([0.15, 0.35, 0.0, -0.55, 0.0, 0.45, 0.0])
        pattern = np.resize(pattern, self.robot.dof)
        return np.clip(mid + pattern * half, lim[:, 0], lim[:, 1])

    def _next_serial(self) -> int:
        self._serial += 1
        return self._serial

    def _solve_and_show(self, position: np.ndarray, wxyz: np.ndarray) -> ViewSolution:
        with self._lock:
            warm = self.solution.q if self.warm_start and self.solution is not None else None
            sol = self.solving.solve(position, wxyz, self.full_pose, warm, self._next_serial)
            self._show(sol)
            return sol

    def _solve_failed(self, exc: Exception) -> None:
        self.last_error = str(exc)
        self.panel.status_md.content = f"**error:** {exc}"

    def _show(self, sol: ViewSolution, note: str | None = None) -> None:
        reached = sol.success if self.scene is None else self.solving.reached(sol)
        self.drawings.show(sol, reached, mark_collisions=self.scene is not None)
        self.panel.show(sol, reached, note)
        self.solution = sol
        if self.drawings.collision_spheres is not None and bool(self.panel.show_spheres_gui.value):
            self.drawings.draw_spheres(self.scene, sol.q, sol.colliding)
        self.last_error = None

    def _connect(self) -> None:
        """The callbacks of the gizmo and the panel: what a client's edits do."""
        drawings, panel = self.drawings, self.panel
        gizmo = drawings.gizmo

        @gizmo.on_update
        def _(event) -> None:
            self._thread.request(np.array(gizmo.position), np.array(gizmo.wxyz))

        @panel.target_gui.on_update
        def _(event) -> None:
            if event.client_id is None:  # our own write-back, not a user edit
                return
            position = np.array(panel.target_gui.value, dtype=np.float64)
            gizmo.position = position
            self._thread.request(position, np.array(gizmo.wxyz))

        @panel.full_pose_gui.on_update
        def _(event) -> None:
            if event.client_id is None:
                return
            self.full_pose = bool(panel.full_pose_gui.value)
            gizmo.disable_rotations = not self.full_pose
            self._thread.request(np.array(gizmo.position), np.array(gizmo.wxyz))

        @panel.path_button.on_click
        def _(event) -> None:
            def plan_and_replay() -> None:
                try:
                    self.plan_path(
                        str(panel.path_shape_gui.value),
                        float(panel.path_size_gui.value),
                        int(panel.path_points_gui.value),
                    )
                    self.replay()
                except Exception as exc:  # keep serving: the message goes on screen
                    log.exception("path failed")
                    self.last_error = str(exc)
                    panel.path_md.content = f"**error:** {exc}"

            # replaying takes seconds: off viser's callback thread
            threading.Thread(target=plan_and_replay, name="ikml-view-path", daemon=True).start()

        @panel.home_button.on_click
        def _(event) -> None:
            home = self.robot.fk(torch.as_tensor(self._home_q())[None])[0].numpy()
            gizmo.wxyz = (1.0, 0.0, 0.0, 0.0)
            self.set_target(home)

        for slider in panel.joint_sliders:

            @slider.on_update
            def _(event) -> None:
                if event.client_id is None:
                    return
                self.set_joints(panel.joints_rad())

        @panel.show_seed_gui.on_update
        def _(event) -> None:
            drawings.seed_arm.set_visible(
                bool(panel.show_seed_gui.value) and self.solving.seed_stage is not None
            )

        @panel.show_frames_gui.on_update
        def _(event) -> None:
            drawings.arm.show_frames(bool(panel.show_frames_gui.value))

        @panel.show_workspace_gui.on_update
        def _(event) -> None:
            self.show_workspace(bool(panel.show_workspace_gui.value))

        @panel.show_dataset_gui.on_update
        def _(event) -> None:
            self.show_dataset(bool(panel.show_dataset_gui.value))

        @panel.show_spheres_gui.on_update
        def _(event) -> None:
            if event.client_id is None:
                return
            self.show_collision_spheres(bool(panel.show_spheres_gui.value))
