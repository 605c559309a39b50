"""`World`: the obstacles around the robot, in metres and radians in the robot's base frame.

Primitives: boxes (oriented, ``rpy`` in radians), spheres and capsules; point clouds and meshes
become spheres (a point cloud: one sphere per occupied voxel of side ``2 r / sqrt(3)``, so the
voxel lies inside its sphere; a mesh: its surface and vertices sampled into such voxels). The
world is data: `World.packed` lays it out as one float64 row per primitive for the compiled
kernel (`ikml.kernels.chain`), and `distances` gives the same signed distances in torch,
differentiably.

Row layout of `World.packed` (``ROW`` = 20 columns): ``[kind, bx, by, bz, br, p0 .. p14]`` with
(bx, by, bz, br) a bounding sphere (the broad phase) and p the primitive:

- ``KIND_SPHERE`` (0): p = [cx, cy, cz, r];
- ``KIND_BOX`` (1): p = [cx, cy, cz, hx, hy, hz, R00, R01, R02, R10, R11, R12, R20, R21, R22]
  (h the half sizes, R the box's rotation: box frame -> base frame);
- ``KIND_CAPSULE`` (2): p = [ax, ay, az, bx, by, bz, r] (the segment a-b and the radius).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ikml.robot.transforms import rot_x, rot_y, rot_z

__all__ = ["KIND_BOX", "KIND_CAPSULE", "KIND_SPHERE", "ROW", "World"]

KIND_SPHERE, KIND_BOX, KIND_CAPSULE = 0, 1, 2
ROW = 20
#: coordinates and sizes beyond this [m] are refused: a unit slip (mm given for m)
MAX_ABS_M = 100.0


def _vec(value: Any, n: int, what: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be {n} numbers, got {value!r}") from None
    if arr.shape != (n,) or not np.isfinite(arr).all():
        raise ValueError(f"{what} must be {n} finite numbers, got {value!r}")
    if (np.abs(arr) > MAX_ABS_M).any():
        raise ValueError(f"{what} is beyond {MAX_ABS_M:g} m: {value!r} (metres, not mm?)")
    return arr


def _positive(value: Any, what: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be a positive number [m], got {value!r}") from None
    if not (0.0 < v <= MAX_ABS_M):
        raise ValueError(f"{what} must be a positive number of metres, got {value!r}")
    return v


def _keys(item: Any, allowed: set[str], required: set[str], what: str) -> Mapping:
    if not isinstance(item, Mapping):
        raise ValueError(f"{what} must be a mapping with keys {sorted(allowed)}, got {item!r}")
    unknown = set(item) - allowed
    missing = required - set(item)
    if unknown or missing:
        raise ValueError(
            f"{what}: unknown keys {sorted(unknown)}, missing keys {sorted(missing)} "
            f"(allowed: {sorted(allowed)})"
        )
    return item


def voxel_spheres(points_m: np.ndarray, radius_m: float) -> np.ndarray:
    """(N, 3) points [m] -> (K, 4) spheres [cx, cy, cz, r]: one per occupied voxel of side
    ``2 r / sqrt(3)``, centred on the voxel, so every point lies inside its voxel's sphere."""
    pts = np.asarray(points_m, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.isfinite(pts).all():
        raise ValueError(f"points must be finite (N, 3) [m], got shape {pts.shape}")
    if len(pts) == 0:
        return np.zeros((0, 4))
    side = 2.0 * radius_m / math.sqrt(3.0)
    cells = np.unique(np.floor(pts / side).astype(np.int64), axis=0)
    centres = (cells + 0.5) * side
    return np.hstack([centres, np.full((len(centres), 1), radius_m)])


class World:
    """Obstacles in the robot's base frame [m, rad].

    Args:
        boxes: ``{"center": (x, y, z), "size": (sx, sy, sz), "rpy": (r, p, y)}`` each (full
            edge lengths; rpy optional, R = Rz(y) Ry(p) Rx(r) as in URDF).
        spheres: ``{"center": (x, y, z), "radius": r}`` each.
        capsules: ``{"a": (x, y, z), "b": (x, y, z), "radius": r}`` each.
        points: (N, 3) a point cloud [m], covered by spheres of ``point_radius_m``.
        meshes: ``{"path": file, "pose": (4, 4) optional, "scale": s optional}`` or
            ``{"vertices": (V, 3), "faces": (F, 3)}`` each (needs trimesh, the ``[view]``
            extra): the surface sampled every ``point_radius_m`` and covered like a point cloud.
        point_radius_m: radius of the spheres of points and meshes.
    """

    def __init__(
        self,
        boxes: Iterable[Mapping] = (),
        spheres: Iterable[Mapping] = (),
        capsules: Iterable[Mapping] = (),
        points: np.ndarray | Sequence[Sequence[float]] | None = None,
        meshes: Iterable[Mapping] = (),
        point_radius_m: float = 0.01,
    ) -> None:
        self.point_radius_m = _positive(point_radius_m, "point_radius_m")
        rows: list[np.ndarray] = []
        self.boxes, self.spheres, self.capsules = [], [], []
        for i, item in enumerate(boxes or ()):
            b = _keys(item, {"center", "size", "rpy"}, {"center", "size"}, f"boxes[{i}]")
            c = _vec(b["center"], 3, f"boxes[{i}].center")
            size = _vec(b["size"], 3, f"boxes[{i}].size")
            if (size <= 0).any():
                raise ValueError(f"boxes[{i}].size must be positive [m], got {b['size']!r}")
            rpy = _vec(b.get("rpy", (0.0, 0.0, 0.0)), 3, f"boxes[{i}].rpy")
            rot = rot_z(rpy[2]) @ rot_y(rpy[1]) @ rot_x(rpy[0])
            half = size / 2
            row = np.zeros(ROW)
            row[0] = KIND_BOX
            row[1:4], row[4] = c, float(np.linalg.norm(half))
            row[5:8], row[8:11], row[11:20] = c, half, rot.reshape(-1)
            rows.append(row)
            self.boxes.append({"center": c, "size": size, "rpy": rpy})
        for i, item in enumerate(spheres or ()):
            s = _keys(item, {"center", "radius"}, {"center", "radius"}, f"spheres[{i}]")
            c = _vec(s["center"], 3, f"spheres[{i}].center")
            r = _positive(s["radius"], f"spheres[{i}].radius")
            rows.append(self._sphere_row(c, r))
            self.spheres.append({"center": c, "radius": r})
        for i, item in enumerate(capsules or ()):
            k = _keys(item, {"a", "b", "radius"}, {"a", "b", "radius"}, f"capsules[{i}]")
            a, b = _vec(k["a"], 3, f"capsules[{i}].a"), _vec(k["b"], 3, f"capsules[{i}].b")
            r = _positive(k["radius"], f"capsules[{i}].radius")
            row = np.zeros(ROW)
            row[0] = KIND_CAPSULE
            row[1:4], row[4] = (a + b) / 2, float(np.linalg.norm(b - a)) / 2 + r
            row[5:8], row[8:11], row[11] = a, b, r
            rows.append(row)
            self.capsules.append({"a": a, "b": b, "radius": r})
        clouds = []
        if points is not None:
            clouds.append(voxel_spheres(np.asarray(points, dtype=np.float64).reshape(-1, 3)
                                        if np.size(points) else np.zeros((0, 3)),
                                        self.point_radius_m))  # fmt: skip
        for i, item in enumerate(meshes or ()):
            clouds.append(voxel_spheres(self._mesh_points(item, i), self.point_radius_m))
        self.cloud_spheres = np.vstack(clouds) if clouds else np.zeros((0, 4))
        rows.extend(self._sphere_row(s[:3], s[3]) for s in self.cloud_spheres)
        self._packed = np.vstack(rows) if rows else np.zeros((0, ROW))
        self._packed.setflags(write=False)

    @staticmethod
    def _sphere_row(c: np.ndarray, r: float) -> np.ndarray:
        row = np.zeros(ROW)
        row[0] = KIND_SPHERE
        row[1:4], row[4] = c, r
        row[5:8], row[8] = c, r
        return row

    def _mesh_points(self, item: Mapping, i: int) -> np.ndarray:
        from ikml.extras import require

        trimesh = require("trimesh", "view", "World(meshes=...)")
        m = _keys(item, {"path", "pose", "scale", "vertices", "faces"}, set(), f"meshes[{i}]")
        if "path" in m:
            path = Path(str(m["path"]))
            if not path.is_file():
                raise ValueError(f"meshes[{i}].path: no such file {str(path)!r}")
            mesh = trimesh.load(path, force="mesh")
        elif "vertices" in m and "faces" in m:
            mesh = trimesh.Trimesh(np.asarray(m["vertices"], float), np.asarray(m["faces"], int))
        else:
            raise ValueError(f"meshes[{i}] needs 'path' or 'vertices' and 'faces'")
        mesh = mesh.copy()
        if "scale" in m:
            mesh.apply_scale(_positive(m["scale"], f"meshes[{i}].scale"))
        if "pose" in m:
            pose = np.asarray(m["pose"], dtype=np.float64)
            if pose.shape != (4, 4) or not np.isfinite(pose).all():
                raise ValueError(f"meshes[{i}].pose must be a finite (4, 4) transform")
            mesh.apply_transform(pose)
        # surface samples closer than the voxel side: every surface point lies in a covered voxel
        # up to the sampling gap (a tenth of the radius, so the spheres' slack absorbs it)
        area = float(mesh.area)
        spacing = self.point_radius_m / 10
        count = int(min(2e6, max(100, 2 * area / (spacing * spacing))))
        samples, _ = trimesh.sample.sample_surface_even(mesh, count, seed=0)
        return np.vstack([np.asarray(mesh.vertices, dtype=np.float64), samples])

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_config(cls, cfg: Mapping | None) -> World | None:
        """A world from a mapping of `World`'s keyword arguments (a Hydra ``world`` node, a
        parsed YAML file), or None for None / an empty mapping."""
        if cfg is None:
            return None
        if isinstance(cfg, World):
            return cfg
        from omegaconf import DictConfig, OmegaConf

        if isinstance(cfg, DictConfig):
            cfg = OmegaConf.to_container(cfg, resolve=True)
        if not isinstance(cfg, Mapping):
            raise ValueError(f"a world must be a mapping of obstacles, got {type(cfg).__name__}")
        allowed = {"boxes", "spheres", "capsules", "points", "meshes", "point_radius_m", "name",
                   "description"}  # fmt: skip
        unknown = set(cfg) - allowed
        if unknown:
            raise ValueError(f"unknown world keys {sorted(unknown)}; allowed: {sorted(allowed)}")
        kwargs = {k: v for k, v in cfg.items() if k not in ("name", "description")}
        if not any(kwargs.get(k) for k in ("boxes", "spheres", "capsules", "points", "meshes")):
            return None
        return cls(**kwargs)

    @classmethod
    def from_yaml(cls, path: str | Path) -> World:
        """A world from a YAML file of `World`'s keyword arguments (``boxes: [{center: [...],
        size: [...], rpy: [...]}]``, ...); read as data (safe loading: no tags, no code)."""
        import yaml

        path = Path(path)
        if not path.is_file():
            raise ValueError(f"world file not found: {str(path)!r}")
        try:
            data = yaml.safe_load(path.read_text())
        except yaml.YAMLError as exc:
            raise ValueError(f"world file {str(path)!r} is not valid YAML: {exc}") from None
        world = cls.from_config(data or {})
        return world if world is not None else cls()

    # ------------------------------------------------------------------ views
    @property
    def packed(self) -> np.ndarray:
        """(K, ROW) float64 rows, read-only (module docstring)."""
        return self._packed

    def __len__(self) -> int:
        return len(self._packed)

    def __repr__(self) -> str:
        return (
            f"World(boxes={len(self.boxes)}, spheres={len(self.spheres)}, "
            f"capsules={len(self.capsules)}, cloud_spheres={len(self.cloud_spheres)})"
        )

    def distances(self, centers: Tensor, radii: Tensor) -> Tensor:
        """Signed distances of spheres to every obstacle: centers (..., S, 3) [m], radii (S,)
        [m] -> (..., S, K) [m], negative where they overlap. Differentiable in centers (torch,
        the dtype and device of centers)."""
        packed = torch.tensor(self._packed, dtype=centers.dtype, device=centers.device)
        out = torch.empty(*centers.shape[:-1], len(packed), dtype=centers.dtype,
                          device=centers.device)  # fmt: skip
        if len(packed) == 0:
            return out
        kind = packed[:, 0]
        parts = []
        for code, fn in ((KIND_SPHERE, _sphere_sd), (KIND_BOX, _box_sd),
                         (KIND_CAPSULE, _capsule_sd)):  # fmt: skip
            idx = torch.nonzero(kind == code).flatten()
            if len(idx):
                parts.append((idx, fn(centers, packed[idx, 5:])))
        out = torch.cat([p for _, p in parts], dim=-1)
        order = torch.cat([i for i, _ in parts])
        return out[..., torch.argsort(order)] - radii[:, None]


def _sphere_sd(c: Tensor, p: Tensor) -> Tensor:
    """(..., S, 3), (K, 15) -> (..., S, K): centre-to-sphere-surface distance."""
    return _safe_norm(c[..., :, None, :] - p[:, :3]) - p[:, 3]


def _box_sd(c: Tensor, p: Tensor) -> Tensor:
    rot = p[:, 6:15].reshape(-1, 3, 3)
    local = torch.einsum("kji,...skj->...ski", rot, c[..., :, None, :] - p[:, :3])
    q = local.abs() - p[:, 3:6]
    outside = _safe_norm(q.clamp_min(0.0))
    inside = q.amax(dim=-1).clamp_max(0.0)
    return outside + inside


def _capsule_sd(c: Tensor, p: Tensor) -> Tensor:
    a, b, r = p[:, 0:3], p[:, 3:6], p[:, 6]
    ab = b - a
    ap = c[..., :, None, :] - a
    t = ((ap * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-30)).clamp(0.0, 1.0)
    return _safe_norm(ap - t[..., None] * ab) - r


def _safe_norm(x: Tensor) -> Tensor:
    """‖x‖ over the last axis with a finite gradient at 0 (a centre on a surface)."""
    sq = (x * x).sum(-1)
    return torch.where(sq > 0, sq.clamp_min(1e-300).sqrt(), torch.zeros_like(sq))
