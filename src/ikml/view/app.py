"""The viewer: `IKViewer`, a viser server showing one robot solved live by one solver, and
`ViewSolution`, what it shows for one target."""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass

import numpy as np
import torch

from ikml.extras import require
from ikml.problem import DEFAULT_ROT_TOL_DEG, DEFAULT_TOL_MM, IKProblem
from ikml.robot import Robot
from ikml.solvers import Solver
from ikml.view.scene import (
    COLLISION_RGB,
    ArmDrawing,
    SphereDrawing,
    WorldDrawing,
    add_cloud,
    body_clearances,
    height_shaded,
)

__all__ = [
    "ARM_RGB",
    "BEST_EFFORT_RGB",
    "COLLISION_RGB",
    "PATH_SHAPES",
    "SEED_RGB",
    "IKViewer",
    "ViewSolution",
    "check_host",
    "path_targets",
]

log = logging.getLogger(__name__)

ARM_RGB = (232, 126, 34)  # the refined solution
BEST_EFFORT_RGB = (200, 30, 60)  # the best effort on an unreachable target
SEED_RGB = (70, 110, 170)  # the learned seed, drawn faded
TARGET_RGB = (40, 170, 70)
BASE_RGB = (110, 110, 120)  # the base disc (red when the root body collides)
WORKSPACE_RGB = (120, 150, 200)
DATASET_RGB = (150, 80, 190)
PATH_RGB = (40, 170, 70)  # a path step solved within the bound
PATH_BROKEN_RGB = (200, 30, 60)  # a failed waypoint or a flagged flip

#: the paths the viewer draws through its target: a circle in the world y-z plane that starts
#: and ends at the target, or a line along y swept out and back through it
PATH_SHAPES = ("circle", "line")

_SERVER_START_S = 30.0  # viser binds in well under a second; past this it never will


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


def check_host(host) -> None:
    """ValueError unless ``host`` (a name or an address) resolves, and every address it
    resolves to can be bound here: viser retries a bad address on 1000 ports and then waits
    forever."""
    import socket

    if not isinstance(host, str) or not host:
        raise ValueError(f"view.host must be a host name or address, got {host!r}")
    try:
        infos = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except (OSError, UnicodeError) as exc:  # "not..a..host" fails in the idna codec
        raise ValueError(f"view.host {host!r} does not resolve: {exc}") from None
    for family, kind, proto, _, addr in dict.fromkeys(infos):
        with socket.socket(family, kind, proto) as sock:
            try:
                sock.bind((addr[0], 0, *addr[2:]))
            except OSError as exc:
                raise ValueError(
                    f"view.host {host!r} ({addr[0]}) is not an address of this machine: "
                    f"{exc.strerror or exc}"
                ) from None


def _start_server(viser, host: str, port: int):
    """A started viser server on ``host``; ValueError instead of viser's wait without end when
    its server thread dies before it binds (it does on an address it cannot bind)."""
    check_host(host)
    box: dict = {}

    def start() -> None:
        try:
            box["server"] = viser.ViserServer(host=host, port=port, label="ikml", verbose=False)
        except BaseException as exc:  # handed to the caller below
            box["error"] = exc

    starter = threading.Thread(target=start, name="ikml-view-start", daemon=True)
    starter.start()
    starter.join(_SERVER_START_S)
    if "error" in box:
        raise box["error"]
    if "server" not in box:
        raise ValueError(
            f"the viewer's server did not start on {host}:{port} within {_SERVER_START_S:.0f} s"
        )
    return box["server"]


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
        path_method: the method `ikml.solve_path` solves paths with, by name (it takes names);
            None: the solver's name when that names a method (`ikml.available_methods`), else
            the path controls are disabled.
        world: obstacles (`ikml.collision.pack.as_world`: a `World`, a scene name of
            ``conf/world/``, a YAML path or a mapping), or None; drawn, and every solve and
            path keeps the arm clear of them.
        self_collision: also keep the arm's links apart.
        collision_margin_m: a solution is collision-free when every distance is >= this [m].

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
        path_method: str | None = None,
        world=None,
        self_collision: bool = False,
        collision_margin_m: float = 0.0,
    ) -> None:
        viser = require("viser", "view", "ikml.view")
        from ikml.registry import available_methods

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
        self.world_drawing: WorldDrawing | None = None
        self.collision_spheres: SphereDrawing | None = None  # built when first shown

        name = getattr(solver, "name", None)
        self.path_method = path_method or (name if name in available_methods() else None)
        self.path = None  # the last planned ikml.trajectory.PathResult
        self._path_targets: np.ndarray | None = None  # (T, 3) its waypoints' positions [m]
        self._path_serial = 0
        self.robot, self.solver = robot, solver
        self.full_pose, self.warm_start = bool(full_pose), bool(warm_start)
        self.tol_mm, self.rot_tol_deg = float(tol_mm), float(rot_tol_deg)
        self.seed = int(seed)
        self.method_name = method_name or getattr(solver, "name", type(solver).__name__)
        stages = getattr(solver, "stages", None)
        self._seed_stage: Solver | None = stages[0] if stages and len(stages) > 1 else None
        self._lock = threading.RLock()
        self._cv = threading.Condition()
        self._pending: tuple[np.ndarray, np.ndarray] | None = None
        self._closed = False
        self._serial = 0
        self.solution: ViewSolution | None = None
        self.last_error: str | None = None

        self.server = _start_server(viser, host, int(port))
        self.host = host
        self._worker = threading.Thread(target=self._loop, name="ikml-view-solver", daemon=True)
        self._worker.start()
        try:
            q_home = self._home_q()
            self._build_scene(q_home, workspace_m, dataset_m)
            self._build_gui(robot.limits.numpy(), dataset_m is not None, dataset_note)
            self.show_workspace(show_workspace)
            self.show_dataset(show_dataset)
            start = (
                np.asarray(target_m, dtype=np.float64)
                if target_m is not None
                else robot.fk(torch.as_tensor(q_home)[None])[0].numpy()
            )
            # first calls load checkpoints and warm caches: keep that out of the time on screen
            self.solver.solve(
                IKProblem(robot, self._targets(start, np.array([1.0, 0, 0, 0])), scene=self.scene),
                generator=torch.Generator().manual_seed(self.seed),
            )
            self.set_target(start)
        except BaseException:
            self.close()  # a missing checkpoint must not leave a server running
            raise

    # ------------------------------------------------------------------ construction
    @property
    def _slider_scale(self) -> np.ndarray:
        """(n,) slider units per joint unit: degrees per radian, millimetres per metre."""
        return np.where(self.robot.is_prismatic, 1000.0, 180.0 / math.pi)

    def _home_q(self) -> np.ndarray:
        """A bent configuration inside the limits: a readable first picture."""
        lim = self.robot.limits.numpy()
        mid, half = lim.mean(axis=1), (lim[:, 1] - lim[:, 0]) / 2
        pattern = np.array([0.15, 0.35, 0.0, -0.55, 0.0, 0.45, 0.0])
        pattern = np.resize(pattern, self.robot.dof)
        return np.clip(mid + pattern * half, lim[:, 0], lim[:, 1])

    def _build_scene(self, q: np.ndarray, workspace_m, dataset_m) -> None:
        scene = self.server.scene
        reach = self.robot.reach_m
        shoulder = self.robot.shoulder_m.numpy()
        size = 2 * math.ceil(reach + 0.5)
        scene.add_grid(
            "/ground",
            width=size,
            height=size,
            cell_size=0.1,
            section_size=0.5,
            plane="xy",
            cell_color=(215, 215, 215),
            section_color=(170, 170, 170),
        )
        self.base_disc = scene.add_cylinder(
            "/base", radius=0.09, height=0.03, color=BASE_RGB, position=(0.0, 0.0, 0.015)
        )
        if self.world is not None and len(self.world):
            self.world_drawing = WorldDrawing(self.server, "/world", self.world)
        self.seed_arm = ArmDrawing(
            self.server, "/seed", self.robot, q, SEED_RGB, opacity=0.3, radius_m=0.03
        )
        self.seed_arm.set_visible(self._seed_stage is not None)
        self.arm = ArmDrawing(self.server, "/arm", self.robot, q, ARM_RGB, frames=True, meshes=True)
        self.gizmo = scene.add_transform_controls(
            "/target",
            scale=0.3,
            disable_rotations=not self.full_pose,
            depth_test=False,
            line_width=3.0,
        )
        scene.add_icosphere("/target/marker", radius=0.022, color=TARGET_RGB)
        self.gap = scene.add_line_segments(
            "/gap", np.zeros((1, 2, 3)), BEST_EFFORT_RGB, thickness=0.006, visible=False
        )
        self.path_line = scene.add_line_segments(
            "/path", np.zeros((1, 2, 3)), PATH_RGB, thickness=0.005, visible=False
        )
        ws = workspace_m if workspace_m is not None and len(workspace_m) else None
        self.workspace_cloud = None
        if ws is not None:
            rgb = height_shaded(ws, WORKSPACE_RGB)
            self.workspace_cloud = add_cloud(scene, "/workspace", ws, rgb, point_size_m=0.005)
        self.dataset_cloud = add_cloud(
            scene, "/dataset", dataset_m, DATASET_RGB, point_size_m=0.004
        )
        # look at the workspace from the front-right, the look-at point moved right of the arm
        # so that the arm sits left of the GUI panel
        forward = np.array([-1.25, 1.0, -0.45])
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        centre = shoulder - np.array([0.0, 0.0, 0.15 * reach]) + 0.3 * reach * right
        self.server.initial_camera.position = tuple(centre - 2.5 * reach * forward)
        self.server.initial_camera.look_at = tuple(centre)
        self.server.initial_camera.up = (0.0, 0.0, 1.0)
        self.server.initial_camera.fov = math.radians(45.0)

        @self.gizmo.on_update
        def _(event) -> None:
            self._request(np.array(self.gizmo.position), np.array(self.gizmo.wxyz))

    def _build_gui(self, lim: np.ndarray, has_dataset: bool, dataset_note: str) -> None:
        gui = self.server.gui
        gui.configure_theme(control_width="large", dark_mode=False)
        gui.add_markdown(f"**ikml · {self.method_name}** on `{self.robot.name}`")
        self.status_md = gui.add_markdown("solving…")
        self.seed_md = gui.add_markdown(
            f"learned seed ({self._seed_stage.name}), faded"
            if self._seed_stage is not None
            else "no learned stage: seeds are random or the previous solution"
        )
        with gui.add_folder("Target"):
            self.target_gui = gui.add_vector3("position [m]", (0.0, 0.0, 0.0), step=0.001)
            self.full_pose_gui = gui.add_checkbox("full pose (orientation too)", self.full_pose)
            reset = gui.add_button("home")
        # sliders in degrees, prismatic ones in millimetres: the units of configs
        scale = self._slider_scale
        with gui.add_folder("Joints [deg | mm] within limits"):
            self.joint_sliders = [
                gui.add_slider(
                    f"q{i + 1} [{lo * f:.0f}, {hi * f:.0f}] {'mm' if f == 1000.0 else 'deg'}",
                    min=round(lo * f, 1),
                    max=round(hi * f, 1),
                    step=0.1,
                    initial_value=float(np.clip(0.0, lo * f, hi * f)),
                    marks=(round(lo * f), round(0.5 * (lo + hi) * f), round(hi * f)),
                )
                for i, ((lo, hi), f) in enumerate(zip(lim, scale))
            ]
        with gui.add_folder("Path through the target"):
            disabled = self.path_method is None
            self.path_shape_gui = gui.add_dropdown("shape", PATH_SHAPES, disabled=disabled)
            self.path_size_gui = gui.add_number("size [m]", 0.1, min=0.01, max=1.0, step=0.01,
                                                disabled=disabled)  # fmt: skip
            self.path_points_gui = gui.add_number("waypoints", 60, min=2, max=500, step=1,
                                                  disabled=disabled)  # fmt: skip
            self.path_button = gui.add_button("solve and replay", disabled=disabled)
            self.path_md = gui.add_markdown(
                "" if not disabled else "<small>paths need a method by name</small>"
            )
        with gui.add_folder("Show"):
            self.show_seed_gui = gui.add_checkbox(
                "learned seed (faded)",
                self._seed_stage is not None,
                disabled=self._seed_stage is None,
            )
            self.show_frames_gui = gui.add_checkbox("link frames", True)
            self.show_workspace_gui = gui.add_checkbox(
                "workspace point cloud", False, disabled=self.workspace_cloud is None
            )
            self.show_dataset_gui = gui.add_checkbox(
                "dataset reachable set", False, disabled=not has_dataset, hint=dataset_note or None
            )
            if not has_dataset and dataset_note:
                gui.add_markdown(f"<small>{dataset_note}</small>")
            self.show_spheres_gui = gui.add_checkbox(
                "collision spheres",
                False,
                disabled=self.scene is None,
                hint=None
                if self.scene is not None
                else "no collision scene: view.world=<scene> or view.self_collision=true",
            )

        @self.target_gui.on_update
        def _(event) -> None:
            if event.client_id is None:  # our own write-back, not a user edit
                return
            position = np.array(self.target_gui.value, dtype=np.float64)
            self.gizmo.position = position
            self._request(position, np.array(self.gizmo.wxyz))

        @self.full_pose_gui.on_update
        def _(event) -> None:
            if event.client_id is None:
                return
            self.full_pose = bool(self.full_pose_gui.value)
            self.gizmo.disable_rotations = not self.full_pose
            self._request(np.array(self.gizmo.position), np.array(self.gizmo.wxyz))

        @self.path_button.on_click
        def _(event) -> None:
            def plan_and_replay() -> None:
                try:
                    self.plan_path(
                        str(self.path_shape_gui.value),
                        float(self.path_size_gui.value),
                        int(self.path_points_gui.value),
                    )
                    self.replay()
                except Exception as exc:  # keep serving: the message goes on screen
                    log.exception("path failed")
                    self.last_error = str(exc)
                    self.path_md.content = f"**error:** {exc}"

            # replaying takes seconds: off viser's callback thread
            threading.Thread(target=plan_and_replay, name="ikml-view-path", daemon=True).start()

        @reset.on_click
        def _(event) -> None:
            home = self.robot.fk(torch.as_tensor(self._home_q())[None])[0].numpy()
            self.gizmo.wxyz = (1.0, 0.0, 0.0, 0.0)
            self.set_target(home)

        for slider in self.joint_sliders:

            @slider.on_update
            def _(event) -> None:
                if event.client_id is None:
                    return
                q = np.array([s.value for s in self.joint_sliders]) / self._slider_scale
                self.set_joints(q)

        @self.show_seed_gui.on_update
        def _(event) -> None:
            self.seed_arm.set_visible(
                bool(self.show_seed_gui.value) and self._seed_stage is not None
            )

        @self.show_frames_gui.on_update
        def _(event) -> None:
            self.arm.show_frames(bool(self.show_frames_gui.value))

        @self.show_workspace_gui.on_update
        def _(event) -> None:
            self.show_workspace(bool(self.show_workspace_gui.value))

        @self.show_dataset_gui.on_update
        def _(event) -> None:
            self.show_dataset(bool(self.show_dataset_gui.value))

        @self.show_spheres_gui.on_update
        def _(event) -> None:
            if event.client_id is None:
                return
            self.show_collision_spheres(bool(self.show_spheres_gui.value))

    # ------------------------------------------------------------------ public API
    @property
    def port(self) -> int:
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    def show_workspace(self, show: bool) -> None:
        """Show or hide the workspace point cloud (as its checkbox does)."""
        if self.workspace_cloud is not None:
            self.workspace_cloud.visible = bool(show)
            self.show_workspace_gui.value = bool(show)

    def show_dataset(self, show: bool) -> None:
        """Show or hide the dataset's reachable set (as its checkbox does)."""
        if self.dataset_cloud is not None:
            self.dataset_cloud.visible = bool(show)
            self.show_dataset_gui.value = bool(show)

    def show_collision_spheres(self, show: bool) -> None:
        """Show or hide the robot's collision spheres at the shown solution (as the "collision
        spheres" checkbox does; built the first time they are shown). Without a collision
        scene there are none: ValueError."""
        if self.scene is None:
            raise ValueError(
                "no collision scene: collision spheres need world= or self_collision=True"
            )
        with self._lock:
            if show and self.collision_spheres is None:
                _, radii, _ = self.scene.sphere_centers(
                    torch.zeros(1, self.robot.dof, dtype=torch.float64)
                )
                self.collision_spheres = SphereDrawing(self.server, "/collision", radii.numpy())
            if self.collision_spheres is not None:
                if show and self.solution is not None:
                    self._draw_spheres(self.solution.q)
                self.collision_spheres.set_visible(bool(show))
            self.show_spheres_gui.value = bool(show)

    def show_arm(self, show: bool) -> None:
        """Show or hide the solution and the seed drawings."""
        self.arm.set_visible(show)
        self.seed_arm.set_visible(
            show and self._seed_stage is not None and bool(self.show_seed_gui.value)
        )

    def set_target(self, position_m, wxyz=None) -> ViewSolution:
        """Move the gizmo to ``position_m`` (3,) [m] (and ``wxyz`` (4,)), solve, show, return."""
        position = np.asarray(position_m, dtype=np.float64).reshape(3)
        if not np.isfinite(position).all():
            raise ValueError(f"target must be 3 finite numbers [m], got {position.tolist()}")
        if wxyz is not None:
            self.gizmo.wxyz = tuple(np.asarray(wxyz, dtype=np.float64).reshape(4))
        self.gizmo.position = tuple(position)
        return self._solve_and_show(position, np.array(self.gizmo.wxyz))

    def set_joints(self, q_rad) -> ViewSolution:
        """Show the arm at q (n,) [rad] (clamped into the limits); the target follows the flange."""
        q = self.robot.clamp(torch.as_tensor(np.asarray(q_rad, dtype=np.float64)))
        pose = self.robot.fk_pose(q[None])[0].numpy()
        from viser.transforms import SO3

        with self._lock:
            self.gizmo.position = tuple(pose[:3, 3])
            if self.full_pose:
                self.gizmo.wxyz = tuple(SO3.from_matrix(pose[:3, :3]).wxyz)
            clear = self._clearance(q.numpy())
            sol = ViewSolution(
                target_m=pose[:3, 3],
                target_wxyz=np.array(self.gizmo.wxyz) if self.full_pose else None,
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
        """Solve a path through the current target (`path_targets`), from the shown solution,
        and draw it; returns the `ikml.trajectory.PathResult` (q (T, n) [rad], success (T,),
        flips (T - 1,), step_rad (T - 1,)), also kept as ``path``."""
        from ikml.trajectory import solve_path

        if self.path_method is None:
            raise ValueError(
                f"{self.method_name} is not a method by name: paths need path_method=<name>"
            )
        with self._lock:
            position = np.array(self.gizmo.position, dtype=np.float64)
            wxyz = np.array(self.gizmo.wxyz, dtype=np.float64) if self.full_pose else None
            targets = path_targets(position, wxyz, shape, size_m, n_waypoints)
            q0 = self.solution.q if self.solution is not None else self._home_q()
            collision = {}
            if self.scene is not None:
                collision = {
                    "world": self.world,
                    "self_collision": self.self_collision,
                    "collision_margin_m": self.collision_margin_m,
                }
            res = solve_path(
                targets,
                q0,
                method=self.path_method,
                robot=self.robot,
                max_step_rad=max_step_rad,
                tol_mm=self.tol_mm,
                rot_tol_deg=self.rot_tol_deg,
                seed=self.seed,
                **collision,
            )
            points = targets[:, :3, 3] if targets.ndim == 3 else targets
            good = res.success[1:] & res.success[:-1] & ~res.flips  # (T - 1,) per step
            colors = np.where(good.numpy()[:, None, None], PATH_RGB, PATH_BROKEN_RGB)
            self.path_line.points = np.stack([points[:-1], points[1:]], axis=1)  # (T-1, 2, 3)
            self.path_line.colors = np.broadcast_to(colors, (points.shape[0] - 1, 2, 3)).astype(
                np.uint8
            )
            self.path_line.visible = True
            self.path = res
            self._path_targets = points
            self.path_md.content = (
                f"{shape}: {int(res.success.sum())}/{points.shape[0]} waypoints solved, "
                f"{int(res.flips.sum())} flips, largest step {float(res.step_rad.max()):.3f} rad, "
                f"{1000 * res.time_s:.1f} ms"
            )
            return res

    def replay(self, fps: float = 30.0) -> int:
        """Move the arm along the last planned path, ``fps`` waypoints a second (blocking);
        returns the waypoints shown (fewer when the viewer closes meanwhile)."""
        if self.path is None:
            raise ValueError("no path to replay: plan_path first")
        if not (math.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be a finite number > 0, got {fps!r}")
        res, points = self.path, self._path_targets
        shown = 0
        for k in range(res.q.shape[0]):
            if self._closed:
                break
            with self._lock:
                q = res.q[k].detach().double().numpy()
                sol = ViewSolution(
                    target_m=points[k].copy(),
                    target_wxyz=np.array(self.gizmo.wxyz) if self.full_pose else None,
                    q=q,
                    seed_q=None,
                    err_mm=float(res.err_mm[k]),
                    rot_err_deg=None if res.rot_err_deg is None else float(res.rot_err_deg[k]),
                    seed_err_mm=None,
                    success=bool(res.success[k]),
                    iterations=0,
                    time_s=0.0,
                    serial=self._next_serial(),
                    **self._clearance(q),
                )
                flip = k > 0 and bool(res.flips[k - 1])
                self._show(sol, note=f"path waypoint {k + 1}/{res.q.shape[0]}"
                           + (" · flip flagged" if flip else ""))  # fmt: skip
            shown += 1
            time.sleep(1.0 / fps)
        return shown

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
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        self._worker.join(timeout=10)
        self.server.stop()

    def __enter__(self) -> IKViewer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ solving
    def _request(self, position: np.ndarray, wxyz: np.ndarray) -> None:
        """Queue a target from a drag; the solver thread takes the latest one."""
        with self._cv:
            self._pending = (position, wxyz)
            self._cv.notify()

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
                self._solve_and_show(position, wxyz)
            except Exception as exc:  # keep serving: the message goes on screen and to the log
                log.exception("solve failed")
                self.last_error = str(exc)
                self.status_md.content = f"**error:** {exc}"

    def _next_serial(self) -> int:
        self._serial += 1
        return self._serial

    def _targets(self, position: np.ndarray, wxyz: np.ndarray) -> torch.Tensor:
        if not self.full_pose:
            return torch.as_tensor(position, dtype=torch.float64)[None]
        from viser.transforms import SO3

        pose = np.eye(4)
        pose[:3, :3] = SO3(np.asarray(wxyz, dtype=np.float64)).as_matrix()
        pose[:3, 3] = position
        return torch.as_tensor(pose, dtype=torch.float64)[None]

    def _solve_and_show(self, position: np.ndarray, wxyz: np.ndarray) -> ViewSolution:
        with self._lock:
            problem = IKProblem(
                self.robot,
                self._targets(position, wxyz),
                tol_mm=self.tol_mm,
                rot_tol_deg=self.rot_tol_deg,
                scene=self.scene,
            )
            seeds = None
            if self.warm_start and self.solution is not None:
                seeds = torch.as_tensor(self.solution.q, dtype=torch.float64)[None, None]
            res = self.solver.solve(
                problem, seeds, generator=torch.Generator().manual_seed(self.seed)
            )
            seed_q = seed_err = None
            if self._seed_stage is not None:
                # the same call the pipeline made first: its output is the seed it refined
                first = self._seed_stage.solve(
                    problem, seeds, generator=torch.Generator().manual_seed(self.seed)
                )
                seed_q = first.q[0].detach().double().numpy()
                seed_err = float(first.err_mm[0])
            q = res.q[0].detach().double().numpy()
            clear = self._clearance(q)
            if clear and res.min_distance_m is not None:  # the solver's own judgement
                clear["min_distance_m"] = float(res.min_distance_m[0])
                clear["collision_free"] = bool(res.collision_free[0])
            sol = ViewSolution(
                target_m=position.copy(),
                target_wxyz=np.asarray(wxyz, dtype=np.float64) if self.full_pose else None,
                q=q,
                seed_q=seed_q,
                err_mm=float(res.err_mm[0]),
                rot_err_deg=None if res.rot_err_deg is None else float(res.rot_err_deg[0]),
                seed_err_mm=seed_err,
                success=bool(res.success[0]),
                iterations=int(res.iterations[0]),
                time_s=float(res.time_s),
                serial=self._next_serial(),
                **clear,
            )
            self._show(sol)
            return sol

    def _clearance(self, q: np.ndarray) -> dict:
        """The collision fields of a `ViewSolution` at q (n,): {} without a scene."""
        if self.scene is None:
            return {}
        per_body, _, _ = body_clearances(self.scene, q)
        margin = self.scene.margin_m
        low = float(per_body.min()) if len(per_body) else math.inf
        colliding = tuple(b.name for b, d in zip(self.scene.bodies, per_body) if d < margin)
        return {"min_distance_m": low, "collision_free": low >= margin, "colliding": colliding}

    def _draw_spheres(self, q: np.ndarray) -> None:
        _, centers, body = body_clearances(self.scene, q)
        names = np.array([b.name for b in self.scene.bodies])
        red = set(self.solution.colliding) if self.solution is not None else set()
        self.collision_spheres.update(centers, np.isin(names[body], list(red)))

    def _reached(self, sol: ViewSolution) -> bool:
        """The target is met (error within the tolerances), collision-free or not."""
        if sol.success:
            return True
        if sol.collision_free is not False:
            return False  # no scene, or free: failed on the error or the limits
        q = torch.as_tensor(sol.q)[None]
        rot_ok = sol.rot_err_deg is None or sol.rot_err_deg <= self.rot_tol_deg
        return sol.err_mm <= self.tol_mm and rot_ok and bool(self.robot.within_limits(q)[0])

    def _show(self, sol: ViewSolution, note: str | None = None) -> None:
        flange = self.arm.update(sol.q)
        reached = sol.success if self.scene is None else self._reached(sol)
        self.arm.set_color(ARM_RGB if reached else BEST_EFFORT_RGB)
        if self.scene is not None:
            rest = self.arm.mark(sol.colliding)
            self.base_disc.color = COLLISION_RGB if self.arm.names[0] in rest else BASE_RGB
        if sol.seed_q is not None:
            self.seed_arm.update(sol.seed_q)
        self.gap.visible = not reached
        if not reached:
            self.gap.points = np.stack([flange, sol.target_m])[None]
        for slider, value in zip(self.joint_sliders, sol.q * self._slider_scale):
            slider.value = round(float(value), 1)
        self.target_gui.value = tuple(round(float(v), 4) for v in sol.target_m)
        rot = "" if sol.rot_err_deg is None else f", {sol.rot_err_deg:.3g}°"
        if sol.success:
            head = f"**reached**: error {sol.err_mm:.3g} mm{rot}"
        elif reached:
            head = f"**reached, colliding**: error {sol.err_mm:.3g} mm{rot}, links in red"
        else:
            head = (
                f"**unreachable**: the best effort (red) is {sol.err_mm:.1f} mm{rot} "
                "from the target"
            )
        detail = note or f"{sol.iterations} iterations · {1000 * sol.time_s:.1f} ms"
        if sol.min_distance_m is not None:
            state = "collision-free" if sol.collision_free else "colliding"
            distance = (
                f"{1000 * sol.min_distance_m:.1f} mm"
                if math.isfinite(sol.min_distance_m)
                else "none checked"
            )
            detail = f"{detail}  \nmin distance {distance} · {state}"
        self.status_md.content = f"{head}  \n{detail}"
        if sol.seed_err_mm is not None:
            self.seed_md.content = (
                f"learned seed ({self._seed_stage.name}, faded): "
                f"{sol.seed_err_mm:.1f} mm before refinement"
            )
        self.solution = sol
        if self.collision_spheres is not None and bool(self.show_spheres_gui.value):
            self._draw_spheres(sol.q)
        self.last_error = None
