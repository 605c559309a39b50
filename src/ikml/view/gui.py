"""The viewer's page: the handles of its 3D scene (`Drawings`: the arm, the learned seed, the
target gizmo, the path line, the point clouds, the obstacles) and of its GUI panel (`Panel`: the
status, the target, the joint sliders, the path controls, the toggles), how each is built on a
viser server, and how each shows a `ViewSolution`."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ikml.robot import Robot
from ikml.view.paths import PATH_RGB, PATH_SHAPES
from ikml.view.scene import (
    ARM_RGB,
    BASE_RGB,
    BEST_EFFORT_RGB,
    COLLISION_RGB,
    DATASET_RGB,
    SEED_RGB,
    TARGET_RGB,
    WORKSPACE_RGB,
    ArmDrawing,
    SphereDrawing,
    WorldDrawing,
    add_cloud,
    body_clearances,
    height_shaded,
)
from ikml.view.solving import ViewSolution

__all__ = ["Drawings", "Panel", "build_drawings", "build_panel", "slider_scale", "status_text"]


def slider_scale(robot: Robot) -> np.ndarray:
    """(n,) slider units per joint unit: degrees per radian, millimetres per metre (the units
    of configs)."""
    return np.where(robot.is_prismatic, 1000.0, 180.0 / math.pi)


@dataclass
class Drawings:
    """The viewer's scene: handles of viser's scene API and the drawings of `ikml.view.scene`.

    Attributes:
        base_disc: the base (red when the root body collides). world_drawing: the obstacles,
            or None. seed_arm: the learned seed, faded. arm: the shown solution.
        gizmo: the target's transform controls. gap: the line from the best effort's flange to
            an unreached target. path_line: the last planned path.
        workspace_cloud, dataset_cloud: the point clouds, or None without points.
        collision_spheres: the robot's collision spheres, built when first shown, else None.
    """

    base_disc: object
    world_drawing: WorldDrawing | None
    seed_arm: ArmDrawing
    arm: ArmDrawing
    gizmo: object
    gap: object
    path_line: object
    workspace_cloud: object | None
    dataset_cloud: object | None
    collision_spheres: SphereDrawing | None = None

    def show(self, sol: ViewSolution, reached: bool, mark_collisions: bool) -> None:
        """Draw the arm (and the seed) at ``sol``: in `ARM_RGB` when ``reached``, else the best
        effort in `BEST_EFFORT_RGB` with the gap to the target; with ``mark_collisions`` its
        colliding bodies in `COLLISION_RGB`."""
        flange = self.arm.update(sol.q)
        self.arm.set_color(ARM_RGB if reached else BEST_EFFORT_RGB)
        if mark_collisions:
            rest = self.arm.mark(sol.colliding)
            self.base_disc.color = COLLISION_RGB if self.arm.names[0] in rest else BASE_RGB
        if sol.seed_q is not None:
            self.seed_arm.update(sol.seed_q)
        self.gap.visible = not reached
        if not reached:
            self.gap.points = np.stack([flange, sol.target_m])[None]

    def add_collision_spheres(self, server, scene) -> SphereDrawing:
        """The robot's collision spheres of the collision ``scene`` (built once, hidden)."""
        if self.collision_spheres is None:
            q = torch.zeros(1, self.arm.robot.dof, dtype=torch.float64)  # radii only
            _, radii, _ = scene.sphere_centers(q)
            self.collision_spheres = SphereDrawing(server, "/collision", radii.numpy())
        return self.collision_spheres

    def draw_spheres(self, scene, q: np.ndarray, colliding) -> None:
        """Move the collision spheres to q (n,) [rad]; those of the ``colliding`` bodies red."""
        _, centers, body = body_clearances(scene, q)
        names = np.array([b.name for b in scene.bodies])
        self.collision_spheres.update(centers, np.isin(names[body], list(colliding)))


def build_drawings(
    server,
    robot: Robot,
    q: np.ndarray,
    *,
    world=None,
    show_seed: bool = False,
    full_pose: bool = False,
    workspace_m: np.ndarray | None = None,
    dataset_m: np.ndarray | None = None,
) -> Drawings:
    """The viewer's scene on ``server``: the ground, the base, the ``world``'s obstacles (a
    `World`, or None), the arm and the learned seed (shown when ``show_seed``) at q (n,) [rad],
    the target gizmo (it rotates when ``full_pose``), the gap and path lines, and the
    workspace (P, 3) and dataset (M, 3) clouds [m] (hidden)."""
    scene = server.scene
    size = 2 * math.ceil(robot.reach_m + 0.5)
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
    base_disc = scene.add_cylinder(
        "/base", radius=0.09, height=0.03, color=BASE_RGB, position=(0.0, 0.0, 0.015)
    )
    world_drawing = None
    if world is not None and len(world):
        world_drawing = WorldDrawing(server, "/world", world)
    seed_arm = ArmDrawing(server, "/seed", robot, q, SEED_RGB, opacity=0.3, radius_m=0.03)
    seed_arm.set_visible(show_seed)
    arm = ArmDrawing(server, "/arm", robot, q, ARM_RGB, frames=True, meshes=True)
    gizmo = scene.add_transform_controls(
        "/target", scale=0.3, disable_rotations=not full_pose, depth_test=False, line_width=3.0
    )
    scene.add_icosphere("/target/marker", radius=0.022, color=TARGET_RGB)
    gap = scene.add_line_segments(
        "/gap", np.zeros((1, 2, 3)), BEST_EFFORT_RGB, thickness=0.006, visible=False
    )
    path_line = scene.add_line_segments(
        "/path", np.zeros((1, 2, 3)), PATH_RGB, thickness=0.005, visible=False
    )
    ws = workspace_m if workspace_m is not None and len(workspace_m) else None
    workspace_cloud = None
    if ws is not None:
        rgb = height_shaded(ws, WORKSPACE_RGB)
        workspace_cloud = add_cloud(scene, "/workspace", ws, rgb, point_size_m=0.005)
    dataset_cloud = add_cloud(scene, "/dataset", dataset_m, DATASET_RGB, point_size_m=0.004)
    return Drawings(base_disc, world_drawing, seed_arm, arm, gizmo, gap, path_line,
                    workspace_cloud, dataset_cloud)  # fmt: skip


def status_text(sol: ViewSolution, reached: bool, note: str | None = None) -> str:
    """The status lines of ``sol``: reached (collision-free or not) or the best effort, then
    ``note`` (else the iterations and the time), then the min distance with a collision scene."""
    rot = "" if sol.rot_err_deg is None else f", {sol.rot_err_deg:.3g}°"
    if sol.success:
        head = f"**reached**: error {sol.err_mm:.3g} mm{rot}"
    elif reached:
        head = f"**reached, colliding**: error {sol.err_mm:.3g} mm{rot}, links in red"
    else:
        head = f"**unreachable**: the best effort (red) is {sol.err_mm:.1f} mm{rot} from the target"
    detail = note or f"{sol.iterations} iterations · {1000 * sol.time_s:.1f} ms"
    if sol.min_distance_m is not None:
        state = "collision-free" if sol.collision_free else "colliding"
        distance = (
            f"{1000 * sol.min_distance_m:.1f} mm"
            if math.isfinite(sol.min_distance_m)
            else "none checked"
        )
        detail = f"{detail}  \nmin distance {distance} · {state}"
    return f"{head}  \n{detail}"


@dataclass
class Panel:
    """The viewer's GUI panel: handles of viser's GUI API.

    Attributes:
        status_md, seed_md: the solution's status, the learned seed's line.
        target_gui: the target position [m]. full_pose_gui: full-pose targets on or off.
        home_button: back to the home target. joint_sliders: one per joint, in
            ``slider_scale`` units (deg, mm) within the limits.
        path_shape_gui, path_size_gui, path_points_gui, path_button, path_md: the path controls
            and the last path's summary.
        show_seed_gui, show_frames_gui, show_workspace_gui, show_dataset_gui,
            show_spheres_gui: the toggles.
        slider_scale: (n,) slider units per joint unit. seed_name: the learned stage's name,
            or None.
    """

    status_md: object
    seed_md: object
    target_gui: object
    full_pose_gui: object
    home_button: object
    joint_sliders: list
    path_shape_gui: object
    path_size_gui: object
    path_points_gui: object
    path_button: object
    path_md: object
    show_seed_gui: object
    show_frames_gui: object
    show_workspace_gui: object
    show_dataset_gui: object
    show_spheres_gui: object
    slider_scale: np.ndarray
    seed_name: str | None

    def joints_rad(self) -> np.ndarray:
        """(n,) [rad | m] the joint sliders' values."""
        return np.array([s.value for s in self.joint_sliders]) / self.slider_scale

    def show(self, sol: ViewSolution, reached: bool, note: str | None = None) -> None:
        """Show ``sol`` (`status_text`), its q on the sliders, its target, its seed's error."""
        for slider, value in zip(self.joint_sliders, sol.q * self.slider_scale):
            slider.value = round(float(value), 1)
        self.target_gui.value = tuple(round(float(v), 4) for v in sol.target_m)
        self.status_md.content = status_text(sol, reached, note)
        if sol.seed_err_mm is not None:
            self.seed_md.content = (
                f"learned seed ({self.seed_name}, faded): "
                f"{sol.seed_err_mm:.1f} mm before refinement"
            )


def build_panel(
    gui,
    robot: Robot,
    *,
    title: str,
    seed_name: str | None = None,
    full_pose: bool = False,
    has_workspace: bool = False,
    has_dataset: bool = False,
    dataset_note: str = "",
    has_scene: bool = False,
) -> Panel:
    """The viewer's panel on viser's ``gui``, headed ``title``; toggles without something to
    show (no learned stage ``seed_name``, no workspace, no dataset, no collision scene) are
    disabled, the dataset's saying why (``dataset_note``)."""
    gui.configure_theme(control_width="large", dark_mode=False)
    gui.add_markdown(title)
    status_md = gui.add_markdown("solving…")
    seed_md = gui.add_markdown(
        f"learned seed ({seed_name}), faded"
        if seed_name is not None
        else "no learned stage: seeds are random or the previous solution"
    )
    with gui.add_folder("Target"):
        target_gui = gui.add_vector3("position [m]", (0.0, 0.0, 0.0), step=0.001)
        full_pose_gui = gui.add_checkbox("full pose (orientation too)", full_pose)
        home_button = gui.add_button("home")
    scale = slider_scale(robot)
    with gui.add_folder("Joints [deg | mm] within limits"):
        joint_sliders = [
            gui.add_slider(
                f"q{i + 1} [{lo * f:.0f}, {hi * f:.0f}] {'mm' if f == 1000.0 else 'deg'}",
                min=round(lo * f, 1),
                max=round(hi * f, 1),
                step=0.1,
                initial_value=float(np.clip(0.0, lo * f, hi * f)),
                marks=(round(lo * f), round(0.5 * (lo + hi) * f), round(hi * f)),
            )
            for i, ((lo, hi), f) in enumerate(zip(robot.limits.numpy(), scale))
        ]
    with gui.add_folder("Path through the target"):
        path_shape_gui = gui.add_dropdown("shape", PATH_SHAPES)
        path_size_gui = gui.add_number("size [m]", 0.1, min=0.01, max=1.0, step=0.01)
        path_points_gui = gui.add_number("waypoints", 60, min=2, max=500, step=1)
        path_button = gui.add_button("solve and replay")
        path_md = gui.add_markdown("")
    with gui.add_folder("Show"):
        show_seed_gui = gui.add_checkbox(
            "learned seed (faded)", seed_name is not None, disabled=seed_name is None
        )
        show_frames_gui = gui.add_checkbox("link frames", True)
        show_workspace_gui = gui.add_checkbox(
            "workspace point cloud", False, disabled=not has_workspace
        )
        show_dataset_gui = gui.add_checkbox(
            "dataset reachable set", False, disabled=not has_dataset, hint=dataset_note or None
        )
        if not has_dataset and dataset_note:
            gui.add_markdown(f"<small>{dataset_note}</small>")
        show_spheres_gui = gui.add_checkbox(
            "collision spheres",
            False,
            disabled=not has_scene,
            hint=None
            if has_scene
            else "no collision scene: view.world=<scene> or view.self_collision=true",
        )
    return Panel(status_md, seed_md, target_gui, full_pose_gui, home_button, joint_sliders,
                 path_shape_gui, path_size_gui, path_points_gui, path_button, path_md,
                 show_seed_gui, show_frames_gui, show_workspace_gui, show_dataset_gui,
                 show_spheres_gui, scale, seed_name)  # fmt: skip
