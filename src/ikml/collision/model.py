"""`CollisionModel`: a robot's collision geometry as data (spheres on the chain frames that carry
them, and the self-collision pairs to check), built from its URDF or, for a DH robot, from
``conf/collision/<robot>.yaml``; cached per robot, URDF, SRDF and options.

Bodies. One per URDF link that has ``<collision>`` geometry and rides rigidly on a frame of the
robot's chain (``robot.chain``'s serial frames, its *carrier*):

- a link of the chain itself (its carrier is its own frame), the chain's root link included
  (for self-collision: the elbow into the base);
- a link attached to a chain link through fixed joints (the Panda's ``panda_hand`` after
  ``panda_link8``; carrier: the nearest chain link above it);
- a link past the last movable joint of the chain through movable joints, held at fixed values:
  a gripper's fingers (``finger_values``, by default each joint's lower limit; a mimic joint
  follows its source).

Links off the chain through a movable joint before the end (another branch of the tree) and
links above the root are not bodies; ``info["skipped_links"]`` says why. Bodies on the root's
rigid body (frames before the first movable joint) are ``world_exempt``: they stand on the
table and are never checked against the world.

Pairs. Every pair of bodies, minus: those on one rigid body (carriers joined by fixed joints:
they never move relative to each other), adjacent links (parent and child in the URDF tree,
links without geometry skipped, so across fixed joints), and then either the SRDF's
``<disable_collisions>`` (``<package>/srdf/<urdf stem or robot name>.srdf`` next to the urdf
folder, or ``srdf_path``), or without an SRDF the pairs that a sampling pass (``pair_samples``
configurations uniform in the limits, seeded) finds always or never in collision with the sphere
model, as MoveIt's setup assistant does. ``info["pairs"]`` counts each rule; ``info["disabled"]``
lists each removed pair with its rule.

Units: metres; arrays float64 (indices int64, flags bool), read-only.

Building and caching one: `ikml.collision.build`.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ikml.files import atomic_path

__all__ = ["FORMAT", "Body", "CollisionModel"]

#: the version of the cache file's layout and of the build rules (part of every key)
FORMAT = 3
_F64 = torch.float64
_ARRAYS = (
    "carrier_of_body", "world_exempt", "link_poses_m", "centers_m", "radii_m", "body_of_sphere",
    "bound_centers_m", "bound_radii_m", "pairs",
)  # fmt: skip


@dataclass(frozen=True, eq=False)
class Body:
    """One body of a `CollisionModel` (a view of its arrays).

    Attributes:
        name: the URDF link (for a DH robot: the chain frame).
        carrier: the chain frame whose pose the body rides on rigidly.
        centers_m: (k, 3) sphere centres in the carrier's frame [m].
        radii_m: (k,) [m].
        world_exempt: never checked against the world (the base on the table).
        link_pose_m: (4, 4) the link's frame in the carrier's frame [m].
    """

    name: str
    carrier: str
    centers_m: np.ndarray
    radii_m: np.ndarray
    world_exempt: bool
    link_pose_m: np.ndarray


@dataclass(frozen=True, eq=False)
class CollisionModel:
    """A robot's spheres and self-collision pairs; nb bodies, S spheres, C carriers, P pairs.

    Attributes:
        robot_name, robot_hash: the robot it was built for (`sphere_poses` refuses another).
        body_names: (nb,) link names.
        carriers: (C,) the distinct carrier frames, in chain order (frames of
            ``robot.chain.get_frame_names(exclude_fixed=False)``).
        carrier_of_body: (nb,) int64 index into ``carriers``.
        world_exempt: (nb,) bool.
        link_poses_m: (nb, 4, 4) each body's link frame in its carrier's frame [m].
        centers_m: (S, 3) sphere centres in their carrier's frame [m], grouped by body.
        radii_m: (S,) [m].
        body_of_sphere: (S,) int64 index into the bodies.
        bound_centers_m: (nb, 3) per body, the centre of a sphere enclosing all its spheres, in
            its carrier's frame [m] (the broad phase).
        bound_radii_m: (nb,) [m].
        pairs: (P, 2) int64 body indices (i < j) of the self-collision pairs to check.
        info: JSON-able: the key, the sources and their digests, the options, per-body fit
            numbers, skipped links and held joints, the pair counts by rule.
    """

    robot_name: str
    robot_hash: str
    body_names: tuple[str, ...]
    carriers: tuple[str, ...]
    carrier_of_body: np.ndarray
    world_exempt: np.ndarray
    link_poses_m: np.ndarray
    centers_m: np.ndarray
    radii_m: np.ndarray
    body_of_sphere: np.ndarray
    bound_centers_m: np.ndarray
    bound_radii_m: np.ndarray
    pairs: np.ndarray
    info: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        kinds = {
            "carrier_of_body": np.int64, "world_exempt": np.bool_, "link_poses_m": np.float64,
            "centers_m": np.float64, "radii_m": np.float64, "body_of_sphere": np.int64,
            "bound_centers_m": np.float64, "bound_radii_m": np.float64, "pairs": np.int64,
        }  # fmt: skip
        for key, dtype in kinds.items():
            arr = np.array(getattr(self, key), dtype=dtype)
            arr.setflags(write=False)
            object.__setattr__(self, key, arr)
        object.__setattr__(self, "body_names", tuple(self.body_names))
        object.__setattr__(self, "carriers", tuple(self.carriers))
        nb, s = len(self.body_names), len(self.radii_m)
        shapes = {
            "carrier_of_body": (nb,), "world_exempt": (nb,), "link_poses_m": (nb, 4, 4),
            "centers_m": (s, 3), "body_of_sphere": (s,), "bound_centers_m": (nb, 3),
            "bound_radii_m": (nb,),
        }  # fmt: skip
        for key, shape in shapes.items():
            if getattr(self, key).shape != shape:
                raise ValueError(
                    f"collision model: {key} has shape {getattr(self, key).shape}, expected {shape}"
                )
        if self.pairs.ndim != 2 or self.pairs.shape[1] != 2:
            raise ValueError(f"collision model: pairs must be (P, 2), got {self.pairs.shape}")
        if nb and (
            self.carrier_of_body.min() < 0 or self.carrier_of_body.max() >= len(self.carriers)
        ):
            raise ValueError("collision model: carrier_of_body out of range")
        if s and (self.body_of_sphere.min() < 0 or self.body_of_sphere.max() >= nb):
            raise ValueError("collision model: body_of_sphere out of range")
        if len(self.pairs) and (self.pairs.min() < 0 or self.pairs.max() >= nb):
            raise ValueError("collision model: pairs out of range")
        if not (np.isfinite(self.centers_m).all() and (self.radii_m > 0).all()):
            raise ValueError("collision model: sphere centres must be finite and radii > 0")
        object.__setattr__(self, "_memo", {})

    # ------------------------------------------------------------------ views
    @property
    def n_bodies(self) -> int:
        return len(self.body_names)

    @property
    def n_spheres(self) -> int:
        return len(self.radii_m)

    @property
    def carrier_of_sphere(self) -> np.ndarray:
        """(S,) int64 index into ``carriers``."""
        return self.carrier_of_body[self.body_of_sphere]

    @property
    def bodies(self) -> tuple[Body, ...]:
        return tuple(self.body(i) for i in range(self.n_bodies))

    def body(self, which: int | str) -> Body:
        """A body by index or link name."""
        i = self.body_names.index(which) if isinstance(which, str) else int(which)
        sel = self.body_of_sphere == i
        return Body(
            self.body_names[i], self.carriers[self.carrier_of_body[i]], self.centers_m[sel],
            self.radii_m[sel], bool(self.world_exempt[i]), self.link_poses_m[i],
        )  # fmt: skip

    def pair_names(self) -> list[tuple[str, str]]:
        return [(self.body_names[a], self.body_names[b]) for a, b in self.pairs]

    def carrier_frame_indices(self, robot) -> np.ndarray:
        """(C,) int64: each carrier's index in ``robot.chain.get_frame_names(exclude_fixed=
        False)``."""
        names = list(robot.chain.get_frame_names(exclude_fixed=False))
        missing = [c for c in self.carriers if c not in names]
        if missing:
            raise ValueError(f"carriers {missing} are not frames of robot {robot.name!r}: {names}")
        return np.array([names.index(c) for c in self.carriers], dtype=np.int64)

    # ------------------------------------------------------------------ torch
    def _check_robot(self, robot) -> None:
        if robot.hash != self.robot_hash:
            raise ValueError(
                f"collision model was built for robot {self.robot_name!r} (hash "
                f"{self.robot_hash}), not {robot.name!r} (hash {robot.hash}): build one for it "
                f"with ikml.collision.build_collision_model(robot)"
            )

    def _chain(self, robot, device: torch.device):
        chain = robot.chain
        if torch.device(chain.device) == device and chain.dtype == _F64:
            return chain
        key = ("chain", id(robot.chain), str(device))
        hit = self._memo.get(key)
        if hit is None:
            hit = robot.chain.to(dtype=_F64, device=device)
            self._memo[key] = hit
        return hit

    def _consts(self, device: torch.device) -> dict[str, Tensor]:
        key = ("consts", str(device))
        hit = self._memo.get(key)
        if hit is None:
            sa, sb, pid = [], [], []
            for p, (a, b) in enumerate(self.pairs):
                ia = np.flatnonzero(self.body_of_sphere == a)
                ib = np.flatnonzero(self.body_of_sphere == b)
                sa.append(np.repeat(ia, len(ib)))
                sb.append(np.tile(ib, len(ia)))
                pid.append(np.full(len(ia) * len(ib), p))
            cat = lambda xs: torch.as_tensor(  # noqa: E731
                np.concatenate(xs) if xs else np.zeros(0, np.int64), device=device
            )
            hit = {
                "centers": torch.tensor(self.centers_m, dtype=_F64, device=device),
                "radii": torch.tensor(self.radii_m, dtype=_F64, device=device),
                "carrier": torch.tensor(self.carrier_of_sphere, device=device),
                "sa": cat(sa), "sb": cat(sb), "pid": cat(pid),
            }  # fmt: skip
            self._memo[key] = hit
        return hit

    def carrier_poses(self, robot, q: Tensor | np.ndarray) -> Tensor:
        """The carriers' poses in the base frame: q (..., n) -> (..., C, 4, 4) float64, through
        ``robot.chain.forward_kinematics(robot.full_q(q), end_only=False)`` (differentiable)."""
        self._check_robot(robot)
        q = torch.as_tensor(q)
        if not torch.is_floating_point(q) or q.shape[-1:] != (robot.dof,):
            raise ValueError(
                f"q must be floating (..., {robot.dof}), got {q.dtype} {tuple(q.shape)}"
            )
        batch = q.shape[:-1]
        flat = q.reshape(-1, robot.dof).to(_F64)
        fk = self._chain(robot, flat.device).forward_kinematics(robot.full_q(flat), end_only=False)
        n = flat.shape[0]
        mats = [fk[c].get_matrix().expand(n, 4, 4) for c in self.carriers]
        return torch.stack(mats, dim=1).reshape(*batch, len(self.carriers), 4, 4)

    def sphere_poses(self, robot, q: Tensor | np.ndarray) -> Tensor:
        """World (base-frame) spheres at joint vectors q: (..., n) -> (..., S, 4) float64, the
        last axis (x, y, z, radius) [m]; differentiable in q."""
        k = self._consts(torch.as_tensor(q).device)
        poses = self.carrier_poses(robot, q)[..., k["carrier"], :, :]  # (..., S, 4, 4)
        centres = (poses[..., :3, :3] @ k["centers"][:, :, None])[..., 0] + poses[..., :3, 3]
        radii = k["radii"].expand(*centres.shape[:-1])
        return torch.cat([centres, radii[..., None]], dim=-1)

    def pair_distances(
        self, robot, q: Tensor | np.ndarray, spheres: Tensor | None = None
    ) -> Tensor:
        """Signed distance of each self-collision pair [m]: q (..., n) -> (..., P), the minimum
        over the pair's sphere pairs of |c_a - c_b| - r_a - r_b (negative: penetration); +inf
        where the model has no spheres for a pair. ``spheres``: `sphere_poses` already
        computed at q."""
        s = self.sphere_poses(robot, q) if spheres is None else spheres
        k = self._consts(s.device)
        a, b = s[..., k["sa"], :], s[..., k["sb"], :]
        sq = ((a[..., :3] - b[..., :3]) ** 2).sum(-1)
        d = torch.sqrt(torch.clamp_min(sq, 1e-24)) - a[..., 3] - b[..., 3]
        flat = d.reshape(-1, d.shape[-1])
        out = torch.full((flat.shape[0], len(self.pairs)), math.inf, dtype=d.dtype, device=d.device)
        if flat.shape[-1]:
            out = out.scatter_reduce(
                1, k["pid"].expand(flat.shape[0], -1), flat, reduce="amin", include_self=True
            )
        return out.reshape(*d.shape[:-1], len(self.pairs))

    def self_distances(self, robot, q: Tensor | np.ndarray) -> Tensor:
        """The smallest signed distance over the self-collision pairs [m]: q (..., n) -> (...,)
        (negative: penetration; +inf without pairs)."""
        d = self.pair_distances(robot, q)
        if d.shape[-1] == 0:
            return torch.full(d.shape[:-1], math.inf, dtype=d.dtype, device=d.device)
        return d.amin(dim=-1)

    # ------------------------------------------------------------------ files
    def save(self, path: str | os.PathLike) -> Path:
        """Write the model to ``path`` (.npz: plain arrays and one JSON string, no pickles),
        atomically."""
        path = Path(path)
        meta = {
            "format": FORMAT, "robot_name": self.robot_name, "robot_hash": self.robot_hash,
            "body_names": list(self.body_names), "carriers": list(self.carriers),
            "info": self.info,
        }  # fmt: skip
        arrays = {key: getattr(self, key) for key in _ARRAYS}
        with atomic_path(path) as tmp, open(tmp, "wb") as f:
            np.savez(f, meta=np.array(json.dumps(meta, sort_keys=True, default=str)), **arrays)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> CollisionModel:
        """A model written by `save` (read with ``allow_pickle=False``: data, never code).

        Raises:
            ValueError: not such a file, another format version, or inconsistent arrays.
        """
        try:
            with np.load(Path(path), allow_pickle=False) as z:
                meta = json.loads(str(z["meta"][()]))
                arrays = {key: z[key] for key in _ARRAYS}
        except (OSError, KeyError, ValueError, json.JSONDecodeError) as exc:
            raise ValueError(f"{path}: not a collision model file ({exc})") from exc
        if meta.get("format") != FORMAT:
            raise ValueError(f"{path}: collision model format {meta.get('format')}, not {FORMAT}")
        return cls(
            robot_name=meta["robot_name"], robot_hash=meta["robot_hash"],
            body_names=tuple(meta["body_names"]), carriers=tuple(meta["carriers"]),
            info=meta["info"], **arrays,
        )  # fmt: skip
