"""What the viewer draws: the arm as capsules, link frames and mesh visuals
(`ArmDrawing`), and the point clouds."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ikml.robot import Robot
from ikml.view.meshes import visual_mesh

__all__ = [
    "JOINT_RGB",
    "ArmDrawing",
    "add_cloud",
    "height_shaded",
    "link_poses",
    "z_to",
]

JOINT_RGB = (90, 90, 100)


def z_to(direction: np.ndarray) -> np.ndarray:
    """wxyz of the shortest rotation taking +z onto the unit vector ``direction`` (3,)."""
    z = np.array([0.0, 0.0, 1.0])
    w = 1.0 + float(z @ direction)
    if w < 1e-9:  # antiparallel: half a turn about x
        return np.array([0.0, 1.0, 0.0, 0.0])
    xyz = np.cross(z, direction)
    quat = np.array([w, *xyz])
    return quat / np.linalg.norm(quat)


def link_poses(robot: Robot, q: np.ndarray) -> list[tuple[str, np.ndarray]]:
    """(name, 4x4 pose) of every frame of the serial chain at q (n,), base to flange (mimic
    joints follow their sources)."""
    qt = robot.full_q(torch.as_tensor(q, dtype=torch.float64).reshape(1, -1))
    chain = robot.chain
    poses = chain.forward_kinematics(qt, end_only=False)
    names = chain.get_frame_names(exclude_fixed=False)
    return [(name, poses[name].get_matrix()[0].numpy()) for name in names if name in poses]


class ArmDrawing:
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
        poses = link_poses(robot, q)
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
                mesh = visual_mesh(vis, urdf, link)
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

        poses = link_poses(self.robot, q)
        origins = np.stack([p[:3, 3] for _, p in poses])
        for cyl, (a, b) in zip(self.cylinders, self._segments):
            d = origins[b] - origins[a]
            length = float(np.linalg.norm(d))
            cyl.position = (origins[a] + origins[b]) / 2
            cyl.wxyz = z_to(d / length)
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


def add_cloud(scene, name: str, points_m: np.ndarray | None, rgb, point_size_m: float):
    """A hidden point cloud of ``points_m`` (P, 3) [m] coloured ``rgb`` (one (3,) colour or
    (P, 3) uint8), or None when there are no points."""
    if points_m is None or not len(points_m):
        return None
    return scene.add_point_cloud(
        name,
        points_m.astype(np.float32),
        rgb,
        point_size=point_size_m,
        point_shape="circle",
        visible=False,
    )


def height_shaded(points_m: np.ndarray, rgb) -> np.ndarray:
    """(P, 3) uint8: ``rgb`` darker low and brighter high, so depth reads in a flat cloud."""
    z = points_m[:, 2]
    shade = ((z - z.min()) / max(float(np.ptp(z)), 1e-9))[:, None]
    return (np.array(rgb) * (0.55 + 0.45 * shade)).clip(0, 255).astype(np.uint8)
