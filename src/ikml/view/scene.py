"""What the viewer draws: its palette, the arm as capsules, link frames and mesh visuals
(`ArmDrawing`), the point clouds, and for collision-aware solving the world's obstacles
(`WorldDrawing`), the robot's collision spheres (`SphereDrawing`) and which of its bodies
collide (`body_clearances`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ikml.robot import Robot
from ikml.view.meshes import visual_mesh

__all__ = [
    "ARM_RGB",
    "BASE_RGB",
    "BEST_EFFORT_RGB",
    "COLLISION_RGB",
    "DATASET_RGB",
    "JOINT_RGB",
    "OBSTACLE_RGB",
    "SEED_RGB",
    "SPHERE_RGB",
    "TARGET_RGB",
    "WORKSPACE_RGB",
    "ArmDrawing",
    "SphereDrawing",
    "WorldDrawing",
    "add_cloud",
    "body_clearances",
    "height_shaded",
    "link_poses",
    "z_to",
]

ARM_RGB = (232, 126, 34)  # the refined solution
BEST_EFFORT_RGB = (200, 30, 60)  # the best effort on an unreachable target
SEED_RGB = (70, 110, 170)  # the learned seed, drawn faded
TARGET_RGB = (40, 170, 70)
BASE_RGB = (110, 110, 120)  # the base disc (red when the root body collides)
WORKSPACE_RGB = (120, 150, 200)
DATASET_RGB = (150, 80, 190)
JOINT_RGB = (90, 90, 100)
COLLISION_RGB = (230, 0, 0)  # a body in collision (with the world or another body)
OBSTACLE_RGB = (150, 155, 165)  # the world's obstacles
SPHERE_RGB = (60, 160, 220)  # the robot's collision spheres, when shown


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
        self.names = [link for link, _ in poses]  # the chain's frames, base to flange
        self.frames = []
        self.meshes = []
        # (link, mesh handle, trimesh, frame name, index, offset): what `mark` paints red
        self._mesh_parts: list[tuple] = []
        self._overlays: dict[int, object] = {}  # index into _mesh_parts -> its red copy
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
                handle = scene.add_mesh_trimesh(
                    f"{frame.name}/visual{i}",
                    mesh,
                    wxyz=SO3.from_matrix(offset[:3, :3]).wxyz,
                    position=offset[:3, 3],
                )
                self.meshes.append(handle)
                self._mesh_parts.append((link, handle, mesh, frame.name, i, offset))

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

    def mark(self, links) -> set[str]:
        """Draw the links named in ``links`` (frame names of the chain) in `COLLISION_RGB`:
        the capsule from that frame to the next, or the joint sphere at the frame where its
        link has no length of its own (a housing at a joint), and its mesh visuals (swapped
        for a red copy); the other capsules keep `set_color`'s colour, the other joints and
        meshes are drawn as usual. Call after `set_color`. Returns the names it has nothing
        to draw for (the root frame's, which the viewer's base disc stands for)."""
        wanted = set(links)
        frame_of = {name: k for k, name in enumerate(self.names)}
        ks = {frame_of[link] for link in wanted if link in frame_of}
        drawn: set[int] = set()
        for cyl, (a, _) in zip(self.cylinders, self._segments):
            if a in ks:
                cyl.color = COLLISION_RGB
                drawn.add(a)
        starts = {a for a, _ in self._segments}
        for sphere, k in zip(self.joints, self._joint_ids):
            red = k in ks and k not in starts
            rgb = COLLISION_RGB if red else JOINT_RGB
            if tuple(sphere.color) != rgb:
                sphere.color = rgb
            if red:
                drawn.add(k)
        meshed: set[str] = set()
        for j, (link, handle, mesh, frame_name, i, offset) in enumerate(self._mesh_parts):
            red = link in wanted
            overlay = self._overlays.get(j)
            if red and overlay is None:
                from viser.transforms import SO3

                overlay = self.server.scene.add_mesh_simple(
                    f"{frame_name}/collision{i}",
                    np.asarray(mesh.vertices, dtype=np.float32),
                    np.asarray(mesh.faces, dtype=np.uint32),
                    color=COLLISION_RGB,
                    wxyz=SO3.from_matrix(offset[:3, :3]).wxyz,
                    position=offset[:3, 3],
                )
                self._overlays[j] = overlay
            if overlay is not None and bool(overlay.visible) != red:
                overlay.visible = red
            if bool(handle.visible) == red:
                handle.visible = not red
            if red:
                meshed.add(link)
        return {link for link in wanted if frame_of.get(link) not in drawn} - meshed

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


def rpy_wxyz(rpy) -> np.ndarray:
    """wxyz of R = Rz(yaw) Ry(pitch) Rx(roll), ``rpy`` (3,) [rad]: a URDF's and `World`'s."""
    from viser.transforms import SO3

    from ikml.robot.transforms import rot_x, rot_y, rot_z

    r, p, y = (float(v) for v in np.asarray(rpy, dtype=np.float64).reshape(3))
    return np.asarray(SO3.from_matrix(rot_z(y) @ rot_y(p) @ rot_x(r)).wxyz)


class WorldDrawing:
    """The obstacles of an `ikml.collision.world.World`: boxes (with their rotation), spheres,
    capsules (a cylinder and a sphere at each end) and the spheres of its point clouds and
    meshes (one point cloud, points as wide as the spheres)."""

    def __init__(self, server, name: str, world, rgb=OBSTACLE_RGB, opacity=0.6) -> None:
        scene = server.scene
        shadow = opacity is None
        self.boxes = [
            scene.add_box(
                f"{name}/box{i}",
                color=rgb,
                dimensions=tuple(float(v) for v in b["size"]),
                wxyz=rpy_wxyz(b["rpy"]),
                position=np.asarray(b["center"], dtype=np.float64),
                opacity=opacity,
                cast_shadow=shadow,
            )
            for i, b in enumerate(world.boxes)
        ]
        self.spheres = [
            scene.add_icosphere(
                f"{name}/sphere{i}",
                radius=float(s["radius"]),
                color=rgb,
                position=np.asarray(s["center"], dtype=np.float64),
                opacity=opacity,
                cast_shadow=shadow,
            )
            for i, s in enumerate(world.spheres)
        ]
        self.capsules = []  # (cylinder, sphere at a, sphere at b) per capsule
        for i, c in enumerate(world.capsules):
            a = np.asarray(c["a"], dtype=np.float64)
            b = np.asarray(c["b"], dtype=np.float64)
            r, d = float(c["radius"]), b - a
            length = float(np.linalg.norm(d))
            axis = d / length if length > 1e-9 else np.array([0.0, 0.0, 1.0])
            parts = [
                scene.add_cylinder(
                    f"{name}/capsule{i}",
                    radius=r,
                    height=max(length, 1e-6),
                    color=rgb,
                    wxyz=z_to(axis),
                    position=(a + b) / 2,
                    opacity=opacity,
                    cast_shadow=shadow,
                )
            ]
            for end, p in (("a", a), ("b", b)):
                parts.append(
                    scene.add_icosphere(
                        f"{name}/capsule{i}_{end}",
                        radius=r,
                        color=rgb,
                        position=p,
                        opacity=opacity,
                        cast_shadow=shadow,
                    )
                )
            self.capsules.append(tuple(parts))
        cloud = np.asarray(world.cloud_spheres, dtype=np.float64).reshape(-1, 4)
        self.cloud = None
        if len(cloud):
            self.cloud = scene.add_point_cloud(
                f"{name}/cloud",
                cloud[:, :3].astype(np.float32),
                rgb,
                point_size=float(2 * np.median(cloud[:, 3])),
                point_shape="circle",
            )

    @property
    def handles(self) -> list:
        """Every scene handle of the obstacles."""
        out = [*self.boxes, *self.spheres, *(h for parts in self.capsules for h in parts)]
        return out + ([self.cloud] if self.cloud is not None else [])

    def set_visible(self, visible: bool) -> None:
        for h in self.handles:
            h.visible = visible


class SphereDrawing:
    """The robot's collision spheres (one icosphere each, see-through), moved by `update`."""

    def __init__(self, server, name: str, radii_m, rgb=SPHERE_RGB, opacity=0.45) -> None:
        self.rgb = tuple(rgb)
        self.spheres = [
            server.scene.add_icosphere(
                f"{name}/sphere{i}",
                radius=float(r),
                color=rgb,
                subdivisions=2,
                opacity=opacity,
                cast_shadow=False,
            )
            for i, r in enumerate(np.asarray(radii_m, dtype=np.float64).reshape(-1))
        ]

    def update(self, centers_m: np.ndarray, colliding: np.ndarray) -> None:
        """Move the spheres to ``centers_m`` (S, 3) [m]; those where ``colliding`` (S,) bool
        in `COLLISION_RGB`."""
        for sphere, c, red in zip(self.spheres, centers_m, colliding):
            sphere.position = c
            rgb = COLLISION_RGB if red else self.rgb
            if tuple(sphere.color) != rgb:
                sphere.color = rgb

    def set_visible(self, visible: bool) -> None:
        for sphere in self.spheres:
            sphere.visible = visible


def body_clearances(scene, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """How far each body of a collision scene (`ikml.collision.pack.Scene`) is from colliding
    at q (n,) [rad]: (per body (n_bodies,) [m] the smallest signed distance to the world (not
    for world-exempt bodies) and to the bodies it is paired with, +inf where nothing is checked;
    the sphere centres (S, 3) [m]; each sphere's body (S,)). The minimum over the bodies is
    the scene's `min_distances` at q."""
    with torch.no_grad():
        qt = torch.as_tensor(np.asarray(q, dtype=np.float64)).reshape(1, -1)
        centers, radii, body = scene.sphere_centers(qt)
        c, r = centers[0], radii
        per_body = np.full(len(scene.bodies), np.inf)
        world = scene.world
        if world is not None and len(world):
            exempt = np.array([bool(b.world_exempt) for b in scene.bodies], dtype=bool)
            keep = ~exempt[body]
            if keep.any():
                k = torch.as_tensor(keep)
                d = world.distances(c[k], r[k]).amin(dim=-1).numpy()
                np.minimum.at(per_body, body[keep], d)
        pairs = np.asarray(scene.pairs, dtype=np.int64).reshape(-1, 2)
        cn, rn = c.numpy(), r.numpy()
        if len(pairs):
            gap = np.linalg.norm(cn[:, None] - cn[None], axis=-1) - rn[:, None] - rn[None]
            between = np.full((len(scene.bodies),) * 2, np.inf)
            np.minimum.at(between, (body[:, None], body[None, :]), gap)
            d = between[pairs[:, 0], pairs[:, 1]]
            np.minimum.at(per_body, pairs[:, 0], d)
            np.minimum.at(per_body, pairs[:, 1], d)
    return per_body, cn, body
