"""`python -m ikml.view hybrid=<name>` or `solver=<name>`: drag an IK target in the browser and
watch the arm follow, solved live by the chosen method (viser; ``pip install 'ikml[view]'``).

Examples:
    python -m ikml.view solver=lm                          # http://127.0.0.1:8080
    python -m ikml.view hybrid=dtnr data=small             # learned seed shown faded
    python -m ikml.view solver=lm view.full_pose=true view.port=8081
    python -m ikml.view solver=lm view.screenshot=docs/viewer.png   # headless PNG, then exit

The arm is drawn from its pytorch-kinematics chain: a capsule between consecutive link origins,
a small frame per link, and the URDF's mesh visuals when it has them and they load. The target is
a transform gizmo (translation only, or translation and rotation with ``view.full_pose=true``);
every drag solves the new target with the configured solver (drags arriving during a solve are
merged into the next one). A pipeline's first stage (the learned predictor of a hybrid) is drawn
faded beside the refined solution. A target the solver cannot reach keeps its best effort,
drawn in red with a line to the target. The joint sliders show q within the limits and move the
arm directly (the target follows the flange).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from ikml import cli
from ikml.config import build, get_float, get_int
from ikml.extras import MissingExtra, require
from ikml.method import pick_method
from ikml.problem import IKProblem
from ikml.registry import check_name, conf_dir
from ikml.robot import Robot
from ikml.solvers.protocol import Solver

__all__ = ["IKViewer", "ViewSolution", "build_viewer", "main", "validate"]

log = logging.getLogger(__name__)

ARM_RGB = (232, 126, 34)  # the refined solution
BEST_EFFORT_RGB = (200, 30, 60)  # the best effort on an unreachable target
SEED_RGB = (70, 110, 170)  # the learned seed, drawn faded
JOINT_RGB = (90, 90, 100)
TARGET_RGB = (40, 170, 70)
WORKSPACE_RGB = (120, 150, 200)
DATASET_RGB = (150, 80, 190)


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


def _z_to(direction: np.ndarray) -> np.ndarray:
    """wxyz of the shortest rotation taking +z onto the unit vector ``direction`` (3,)."""
    z = np.array([0.0, 0.0, 1.0])
    w = 1.0 + float(z @ direction)
    if w < 1e-9:  # antiparallel: half a turn about x
        return np.array([0.0, 1.0, 0.0, 0.0])
    xyz = np.cross(z, direction)
    quat = np.array([w, *xyz])
    return quat / np.linalg.norm(quat)


def _link_poses(robot: Robot, q: np.ndarray) -> list[tuple[str, np.ndarray]]:
    """(name, 4x4 pose) of every frame of the serial chain at q (n,), base to flange."""
    qt = torch.as_tensor(q, dtype=torch.float64).reshape(1, -1)
    chain = robot.chain
    poses = chain.forward_kinematics(qt, end_only=False)
    names = chain.get_frame_names(exclude_fixed=False)
    return [(name, poses[name].get_matrix()[0].numpy()) for name in names if name in poses]


def _resolve_mesh(filename: str, urdf_path: Path) -> Path | None:
    """A URDF mesh reference (``package://pkg/meshes/a.stl``, ``file://…``, relative) as a file
    inside the URDF's package folder (the URDF's folder or its parent), else None: a name from a
    file must not reach outside its folder."""
    root = urdf_path.parent.parent.resolve()
    rest = filename
    if rest.startswith("package://"):
        rest = rest[len("package://") :].split("/", 1)[-1]
    elif rest.startswith("file://"):
        rest = rest[len("file://") :]
    candidates = (
        [Path(rest)]
        if Path(rest).is_absolute()
        else [urdf_path.parent / rest, urdf_path.parent.parent / rest]
    )
    for cand in candidates:
        resolved = cand.resolve()
        if resolved.is_file() and resolved.is_relative_to(root):
            return resolved
    return None


def _visual_mesh(vis, urdf: Path, link: str):
    """A pytorch-kinematics visual as a trimesh, or None (logged) when it cannot be drawn."""
    import trimesh

    kind, param = vis.geom_type, vis.geom_param
    if kind == "box" and param is not None:
        return trimesh.creation.box(extents=np.asarray(param, dtype=float))
    if kind == "cylinder" and param is not None:
        return trimesh.creation.cylinder(radius=float(param[0]), height=float(param[1]))
    if kind == "sphere" and param is not None:
        return trimesh.creation.icosphere(radius=float(param))
    if kind != "mesh" or not param:
        return None
    ref, scale = str(param[0]), param[1] if len(param) > 1 else None
    path = _resolve_mesh(ref, urdf)
    if path is None:
        log.warning(
            "mesh %r of link %s is not a file inside %s: skipped", ref, link, urdf.parent.parent
        )
        return None
    try:
        mesh = trimesh.load(path, force="mesh")
    except Exception as exc:  # trimesh raises assorted loader errors
        log.warning("mesh %s of link %s does not load (%s): skipped", path, link, exc)
        return None
    if scale is not None:
        mesh.apply_scale(np.broadcast_to(np.asarray(scale, dtype=float), (3,)))
    return mesh


class _ArmDrawing:
    """One configuration of the arm in the scene: capsules (a cylinder per link, a sphere per
    joint), optionally link frames and mesh visuals; moved in place by `update`."""

    def __init__(
        self,
        server,
        name: str,
        robot: Robot,
        q: np.ndarray,
        rgb,
        opacity=None,
        radius_m: float = 0.035,
        frames: bool = False,
        meshes: bool = False,
    ) -> None:
        self.server, self.name, self.robot = server, name, robot
        poses = _link_poses(robot, q)
        origins = np.stack([p[:3, 3] for _, p in poses])
        self._segments = [
            (k, k + 1)
            for k in range(len(poses) - 1)
            if np.linalg.norm(origins[k + 1] - origins[k]) > 1e-6
        ]
        joint_ids = sorted({k for seg in self._segments for k in seg})
        scene = server.scene
        self.cylinders = [
            scene.add_cylinder(
                f"{name}/link{i}",
                radius=radius_m,
                height=1.0,
                color=rgb,
                opacity=opacity,
                cast_shadow=opacity is None,
            )
            for i, _ in enumerate(self._segments)
        ]
        self._joint_ids = joint_ids
        self.joints = [
            scene.add_icosphere(
                f"{name}/joint{k}",
                radius=radius_m * 1.25,
                color=JOINT_RGB,
                opacity=opacity,
                cast_shadow=opacity is None,
            )
            for k in joint_ids
        ]
        self.frames = []
        self.meshes = []
        if frames or meshes:
            for link, _ in poses:
                self.frames.append(
                    scene.add_frame(
                        f"{name}/frames/{link}",
                        show_axes=frames,
                        axes_length=0.07,
                        axes_radius=0.004,
                    )
                )
        if meshes:
            self._add_meshes(scene, poses)
        self.update(q)

    def _add_meshes(self, scene, poses) -> None:
        """The URDF's visuals (meshes that resolve inside its package and load; boxes,
        cylinders, spheres) as children of the link frames."""
        from viser.transforms import SO3

        source = self.robot.source
        if source.get("kind") != "urdf":
            return
        urdf = Path(source["path"])
        visuals = {f.link.name: f.link.visuals for f in self.robot.chain._serial_frames}
        for (link, _), frame in zip(poses, self.frames):
            for i, vis in enumerate(visuals.get(link, ()) or ()):
                mesh = _visual_mesh(vis, urdf, link)
                if mesh is None:
                    continue
                offset = (
                    vis.offset.get_matrix()[0].double().numpy()
                    if vis.offset is not None
                    else np.eye(4)
                )
                self.meshes.append(
                    scene.add_mesh_trimesh(
                        f"{frame.name}/visual{i}",
                        mesh,
                        wxyz=SO3.from_matrix(offset[:3, :3]).wxyz,
                        position=offset[:3, 3],
                    )
                )

    def update(self, q: np.ndarray) -> np.ndarray:
        """Move the drawing to q (n,); returns the flange position (3,) [m]."""
        from viser.transforms import SO3

        poses = _link_poses(self.robot, q)
        origins = np.stack([p[:3, 3] for _, p in poses])
        for cyl, (a, b) in zip(self.cylinders, self._segments):
            d = origins[b] - origins[a]
            length = float(np.linalg.norm(d))
            cyl.position = (origins[a] + origins[b]) / 2
            cyl.wxyz = _z_to(d / length)
            cyl.height = length
        for sphere, k in zip(self.joints, self._joint_ids):
            sphere.position = origins[k]
        for frame, (_, pose) in zip(self.frames, poses):
            frame.position = pose[:3, 3]
            frame.wxyz = SO3.from_matrix(pose[:3, :3]).wxyz
        return origins[-1]

    def set_color(self, rgb) -> None:
        for cyl in self.cylinders:
            cyl.color = rgb

    def set_visible(self, visible: bool) -> None:
        for h in (*self.cylinders, *self.joints, *self.frames):
            h.visible = visible

    def show_frames(self, show: bool) -> None:
        for frame in self.frames:
            frame.show_axes = show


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
        tol_mm: float = 1.0,
        rot_tol_deg: float = 1.0,
        target_m: np.ndarray | None = None,
        workspace_m: np.ndarray | None = None,
        dataset_m: np.ndarray | None = None,
        dataset_note: str = "",
        seed: int = 0,
        method_name: str | None = None,
        show_workspace: bool = False,
        show_dataset: bool = False,
    ) -> None:
        viser = require("viser", "view", "ikml.view")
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

        self.server = viser.ViserServer(host=host, port=int(port), label="ikml", verbose=False)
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
                IKProblem(robot, self._targets(start, np.array([1.0, 0, 0, 0]))),
                generator=torch.Generator().manual_seed(self.seed),
            )
            self.set_target(start)
        except BaseException:
            self.close()  # a missing checkpoint must not leave a server running
            raise

    # ------------------------------------------------------------------ construction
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
        scene.add_cylinder(
            "/base", radius=0.09, height=0.03, color=(110, 110, 120), position=(0.0, 0.0, 0.015)
        )
        self.seed_arm = _ArmDrawing(
            self.server, "/seed", self.robot, q, SEED_RGB, opacity=0.3, radius_m=0.03
        )
        self.seed_arm.set_visible(self._seed_stage is not None)
        self.arm = _ArmDrawing(
            self.server, "/arm", self.robot, q, ARM_RGB, frames=True, meshes=True
        )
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
        self.workspace_cloud = None
        if workspace_m is not None and len(workspace_m):
            z = workspace_m[:, 2]
            shade = ((z - z.min()) / max(float(np.ptp(z)), 1e-9))[:, None]
            rgb = (np.array(WORKSPACE_RGB) * (0.55 + 0.45 * shade)).clip(0, 255).astype(np.uint8)
            self.workspace_cloud = scene.add_point_cloud(
                "/workspace",
                workspace_m.astype(np.float32),
                rgb,
                point_size=0.005,
                point_shape="circle",
                visible=False,
            )
        self.dataset_cloud = None
        if dataset_m is not None and len(dataset_m):
            self.dataset_cloud = scene.add_point_cloud(
                "/dataset",
                dataset_m.astype(np.float32),
                DATASET_RGB,
                point_size=0.004,
                point_shape="circle",
                visible=False,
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
        with gui.add_folder("Joints [deg] within limits"):
            self.joint_sliders = [
                gui.add_slider(
                    f"q{i + 1} [{math.degrees(lo):.0f}, {math.degrees(hi):.0f}]",
                    min=round(math.degrees(lo), 1),
                    max=round(math.degrees(hi), 1),
                    step=0.1,
                    initial_value=0.0,
                    marks=(round(math.degrees(lo)), 0, round(math.degrees(hi))),
                )
                for i, (lo, hi) in enumerate(lim)
            ]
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
                q = np.radians([s.value for s in self.joint_sliders])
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
            sol = ViewSolution(
                target_m=pose[:3, 3],
                target_wxyz=np.array(self.gizmo.wxyz) if self.full_pose else None,
                q=q.numpy(),
                seed_q=None,
                err_mm=0.0,
                rot_err_deg=0.0 if self.full_pose else None,
                seed_err_mm=None,
                success=True,
                iterations=0,
                time_s=0.0,
                serial=self._next_serial(),
            )
            self._show(sol, note="joints set by hand")
            return sol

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
            sol = ViewSolution(
                target_m=position.copy(),
                target_wxyz=np.asarray(wxyz, dtype=np.float64) if self.full_pose else None,
                q=res.q[0].detach().double().numpy(),
                seed_q=seed_q,
                err_mm=float(res.err_mm[0]),
                rot_err_deg=None if res.rot_err_deg is None else float(res.rot_err_deg[0]),
                seed_err_mm=seed_err,
                success=bool(res.success[0]),
                iterations=int(res.iterations[0]),
                time_s=float(res.time_s),
                serial=self._next_serial(),
            )
            self._show(sol)
            return sol

    def _show(self, sol: ViewSolution, note: str | None = None) -> None:
        flange = self.arm.update(sol.q)
        self.arm.set_color(ARM_RGB if sol.success else BEST_EFFORT_RGB)
        if sol.seed_q is not None:
            self.seed_arm.update(sol.seed_q)
        self.gap.visible = not sol.success
        if not sol.success:
            self.gap.points = np.stack([flange, sol.target_m])[None]
        for slider, value in zip(self.joint_sliders, np.degrees(sol.q)):
            slider.value = round(float(value), 1)
        self.target_gui.value = tuple(round(float(v), 4) for v in sol.target_m)
        rot = "" if sol.rot_err_deg is None else f", {sol.rot_err_deg:.3g}°"
        if sol.success:
            head = f"**reached**: error {sol.err_mm:.3g} mm{rot}"
        else:
            head = (
                f"**unreachable**: the best effort (red) is {sol.err_mm:.1f} mm{rot} "
                "from the target"
            )
        detail = note or f"{sol.iterations} iterations · {1000 * sol.time_s:.1f} ms"
        self.status_md.content = f"{head}  \n{detail}"
        if sol.seed_err_mm is not None:
            self.seed_md.content = (
                f"learned seed ({self._seed_stage.name}, faded): "
                f"{sol.seed_err_mm:.1f} mm before refinement"
            )
        self.solution = sol
        self.last_error = None


# ---------------------------------------------------------------------------------- stage
def _dataset_points(cfg: DictConfig, robot: Robot, n: int, gen: torch.Generator):
    from ikml.data import load_dataset

    if cfg.get("data") is None or n <= 0:
        return None, "no dataset configured (data=<name>)"
    try:
        ds = load_dataset(robot, cfg.data, cfg.paths.data_dir)
    except ValueError as exc:
        return None, str(exc)
    pos = torch.cat([ds.pos_train, ds.pos_test])
    pick = torch.randperm(pos.shape[0], generator=gen)[:n]
    return pos[pick].numpy(), f"dataset {ds.id}"


def validate(cfg: DictConfig) -> None:
    """Every view option this stage reads, checked before anything runs (ValueError names it)."""
    pick_method(cfg, "view")
    check_name(OmegaConf.select(cfg, "robot.name"), "robot")
    vcfg = cfg.get("view")
    if not isinstance(vcfg, DictConfig):
        raise ValueError(f"view must be a mapping of options, got {vcfg!r}")
    if not isinstance(vcfg.get("host"), str) or not vcfg.host:
        raise ValueError(f"view.host must be a host name or address, got {vcfg.get('host')!r}")
    port = get_int(cfg, "view.port", 0)
    if port > 65535:
        raise ValueError(f"view.port must be an integer in 0..65535, got {port}")
    get_int(cfg, "view.seed", 0)
    get_int(cfg, "view.n_workspace_points", 0)
    get_int(cfg, "view.n_dataset_points", 0)
    get_float(cfg, "view.tol_mm", positive=True)
    get_float(cfg, "view.rot_tol_deg", positive=True)
    get_float(cfg, "view.screenshot_settle_s")
    for flag in ("full_pose", "warm_start", "show_workspace", "show_dataset"):
        if not isinstance(vcfg.get(flag), bool):
            raise ValueError(f"view.{flag} must be true or false, got {vcfg.get(flag)!r}")
    target = vcfg.get("target")
    if target is not None:
        values = list(target) if not isinstance(target, str | int | float) else [target]
        if len(values) != 3 or not all(
            isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
            for v in values
        ):
            raise ValueError(f"view.target must be [x, y, z] in metres, got {target!r}")
    size = list(vcfg.get("screenshot_size") or [])
    if len(size) != 2 or not all(isinstance(v, int) and v > 0 for v in size):
        raise ValueError(f"view.screenshot_size must be [width, height] in pixels, got {size}")


def build_viewer(cfg: DictConfig) -> IKViewer:
    """The viewer of a ``view`` config: robot, method, server options, point clouds."""
    from ikml.targets import sample_reachable

    require("viser", "view", "ikml.view")
    validate(cfg)
    group, node = pick_method(cfg, "view")
    vcfg = cfg.view
    robot: Robot = build(cfg.robot, "robot")
    solver = build(node, group, _convert_="partial")
    if not isinstance(solver, Solver):
        raise ValueError(f"{group} config built a {type(solver).__name__}, not a Solver")
    gen = torch.Generator().manual_seed(int(vcfg.seed))
    n_ws = int(vcfg.n_workspace_points)
    workspace = sample_reachable(robot, n_ws, gen)[0].numpy() if n_ws > 0 else None
    dataset, note = _dataset_points(cfg, robot, int(vcfg.n_dataset_points), gen)
    target = None if vcfg.get("target") is None else np.asarray(list(vcfg.target), dtype=float)
    return IKViewer(
        robot,
        solver,
        host=str(vcfg.host),
        port=int(vcfg.port),
        full_pose=bool(vcfg.full_pose),
        warm_start=bool(vcfg.warm_start),
        tol_mm=float(vcfg.tol_mm),
        rot_tol_deg=float(vcfg.rot_tol_deg),
        target_m=target,
        workspace_m=workspace,
        dataset_m=dataset,
        dataset_note="" if dataset is not None else note,
        seed=int(vcfg.seed),
        method_name=str(getattr(solver, "name", group)),
        show_workspace=bool(vcfg.show_workspace),
        show_dataset=bool(vcfg.show_dataset),
    )


@hydra.main(config_path=str(conf_dir()), config_name="view", version_base="1.3")
def main(cfg: DictConfig) -> None:
    with cli.failures("view", cfg):  # bad config or missing checkpoint: one line, no traceback
        try:
            viewer = build_viewer(cfg)
        except MissingExtra as exc:
            raise ValueError(str(exc)) from None
    try:
        if cfg.view.get("screenshot"):
            from ikml.viz.browser import screenshot

            url = f"http://127.0.0.1:{viewer.port}/"
            out = screenshot(
                url,
                cfg.view.screenshot,
                size=tuple(cfg.view.screenshot_size),
                wait_text="Joints",
                settle_s=float(cfg.view.screenshot_settle_s),
            )
            print(f"ikml.view: screenshot of {url} -> {out}")
            return
        print(
            f"ikml.view: {viewer.method_name} on {viewer.robot.name} at {viewer.url} "
            "(Ctrl+C to stop)",
            flush=True,
        )
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.close()


if __name__ == "__main__":
    cli.run(main, "view", "view", validate)
