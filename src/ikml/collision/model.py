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
"""

from __future__ import annotations

import hashlib
import itertools
import json
import logging
import math
import os
import re
import time
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ikml.collision.spheres import SphereFit, capsule_spheres, fit_link, link_geometries
from ikml.files import atomic_path, file_sha256
from ikml.registry import conf_dir, valid_name
from ikml.robot.transforms import homogeneous, rot_axis

__all__ = ["FORMAT", "Body", "CollisionModel", "build_collision_model", "collision_config"]

log = logging.getLogger(__name__)

#: the version of the cache file's layout and of the build rules (part of every key)
FORMAT = 3
#: a pair that every sample of the sampling pass keeps closer than this [m] is "always in
#: collision" (disabled): the model's spheres overlap there by construction, not the links
CONTACT_M = 0.01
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


# ----------------------------------------------------------------------------- building
def _sha(data: bytes | str) -> str:
    return hashlib.sha256(data.encode() if isinstance(data, str) else data).hexdigest()


def _folder_name(name: str) -> str:
    """``name`` as one path component (`ikml.registry.valid_name`); a derived robot's
    ``panda+tool1a2b`` becomes ``panda_tool1a2b`` (the file's key tells models apart)."""
    if valid_name(name):
        return name
    out = re.sub(r"[^A-Za-z0-9_-]", "_", name)[:100] or "_"
    return out if valid_name(out) else f"_{out[:99]}"


def _rigid_groups(robot) -> dict[str, int]:
    """Chain frame -> index of its rigid body (increments at every movable joint)."""
    out, g = {}, 0
    for i, frame in enumerate(robot.chain._serial_frames):
        if i > 0 and frame.joint.joint_type != "fixed":
            g += 1
        out[frame.name] = g
    return out


def _bounding(centres: np.ndarray, radii: np.ndarray) -> tuple[np.ndarray, float]:
    """A sphere enclosing spheres (centre, radius): the centre that minimises the largest
    |c_i - c| + r_i (Nelder-Mead from the centres' bounding-box middle), the radius exact."""
    from scipy.optimize import minimize

    f = lambda c: float(np.max(np.linalg.norm(centres - c, axis=1) + radii))  # noqa: E731
    x0 = 0.5 * (centres.min(0) + centres.max(0))
    if len(radii) == 1:
        return centres[0].copy(), float(radii[0])
    res = minimize(f, x0, method="Nelder-Mead", options={"xatol": 1e-7, "fatol": 1e-9})
    c = res.x if res.fun < f(x0) else x0
    return c, f(c) + 1e-12


def _sample_pairs(
    partial: CollisionModel, robot, samples: int, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """(ever, always) per candidate pair of ``partial`` over ``samples`` seeded configurations
    uniform in the limits: ever in collision (a distance < 0), and always within `CONTACT_M`
    (a pair the spheres cannot hold apart, such as the links either side of an elbow whose
    housings overlap in the model: always "in contact" at the model's resolution)."""
    rng = np.random.default_rng(seed)
    lim = robot.limits.numpy()
    ever = np.zeros(len(partial.pairs), bool)
    always = np.ones(len(partial.pairs), bool)
    for start in range(0, samples, 2048):
        n = min(2048, samples - start)
        q = torch.as_tensor(lim[:, 0] + rng.random((n, robot.dof)) * (lim[:, 1] - lim[:, 0]))
        with torch.no_grad():
            d = partial.pair_distances(robot, q).numpy()
        ever |= (d < 0).any(0)
        always &= (d < CONTACT_M).all(0)
    return ever, always


def _parse_srdf(path: Path) -> list[tuple[str, str, str]]:
    try:
        root = ET.fromstring(path.read_bytes())
    except ET.ParseError as exc:
        raise ValueError(f"SRDF {path} is not well-formed XML: {exc}") from None
    out = []
    for el in root.iter("disable_collisions"):
        a, b = el.get("link1"), el.get("link2")
        if a and b:
            out.append((a, b, el.get("reason") or ""))
    return out


def _find_srdf(urdf_path: Path, robot_name: str) -> Path | None:
    folder = urdf_path.parent.parent / "srdf"
    for stem in dict.fromkeys([urdf_path.stem, robot_name]):
        cand = folder / f"{stem}.srdf"
        if stem and cand.is_file():
            return cand
    return None


def collision_config(name: str, config: str | os.PathLike | Mapping | None = None) -> dict:
    """The collision block of a DH robot: ``config`` (a mapping or a YAML file), else
    ``conf/collision/<name>.yaml``; ``extends: <other>`` merges ``<other>.yaml`` under it.

    Raises:
        ValueError: no such file, or the file is not a mapping with ``bodies``.
    """
    import yaml

    def read(path: Path, seen: tuple[str, ...]) -> dict:
        if not path.is_file():
            raise ValueError(
                f"no collision config {path} for DH robot {name!r}: write its capsules and spheres "
                f"there (see conf/collision/iiwa7.yaml) or pass config="
            )
        data = yaml.safe_load(path.read_text()) or {}
        if not isinstance(data, dict):
            raise ValueError(f"{path}: a collision config must be a mapping")
        base = data.pop("extends", None)
        if base is None:
            return data
        if not valid_name(base) or base in seen:
            raise ValueError(f"{path}: extends {base!r} is not a config name (or a cycle)")
        merged = read(path.parent / f"{base}.yaml", (*seen, base))
        merged.update(data)
        return merged

    if isinstance(config, Mapping):
        data = dict(config)
    elif config is not None:
        data = read(Path(config), ())
    else:
        if not valid_name(name):
            raise ValueError(f"robot name {name!r} is not a config name")
        data = read(conf_dir() / "collision" / f"{name}.yaml", (name,))
    if not isinstance(data.get("bodies"), Mapping) or not data["bodies"]:
        raise ValueError(f"collision config of {name!r} has no bodies")
    return data


def _mm3(v: Any, where: str) -> np.ndarray:
    try:
        arr = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        arr = np.zeros(0)
    if arr.shape != (3,) or not np.isfinite(arr).all():
        raise ValueError(f"{where}: expected [x, y, z] in mm, got {v!r}")
    return arr / 1000.0


def _positive_mm(v: Any, where: str) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        x = math.nan
    if not (math.isfinite(x) and x > 0):
        raise ValueError(f"{where}: expected a radius > 0 in mm, got {v!r}")
    return x / 1000.0


class _Spec:
    """What a model is built from: bodies (name, carrier, link pose, fitter), adjacency, SRDF,
    and the key's ingredients."""

    def __init__(self) -> None:
        self.bodies: list[dict] = []
        self.adjacent: set[frozenset[str]] = set()
        self.srdf: list[tuple[str, str, str]] | None = None
        self.key: dict = {}
        self.info: dict = {}


def _urdf_spec(
    robot, spheres_per_link, finger_values: Mapping[str, float], srdf_path, use_srdf: bool,
    tol_m: float, seed: int,
) -> _Spec:  # fmt: skip
    from ikml.robot.urdf import parse_urdf

    src = robot.source
    urdf_path = Path(src["path"])
    if not urdf_path.is_file():
        raise ValueError(f"robot {robot.name!r}: its URDF {str(urdf_path)!r} is gone")
    text = urdf_path.read_text()
    if src.get("urdf_sha256") and _sha(text) != src["urdf_sha256"]:
        raise ValueError(
            f"robot {robot.name!r}: its URDF {str(urdf_path)!r} changed since the robot was "
            f"built; build the robot again (ikml.load_robot / from_urdf), then its collision model"
        )
    info = parse_urdf(text)
    geoms = link_geometries(text, urdf_path)
    groups = _rigid_groups(robot)
    last = max(groups.values())
    spec = _Spec()
    skipped: dict[str, str] = {}
    held: dict[str, float] = {}
    values = {str(k): float(v) for k, v in (finger_values or {}).items()}

    def hold(joint) -> float | None:
        """The value a joint off the chain is held at, None if it follows a chain joint."""
        if joint.mimic is not None:
            if joint.name in values:
                raise ValueError(
                    f"finger_values[{joint.name!r}]: the joint mimics {joint.mimic[0]!r}; set "
                    f"that one instead"
                )
            source = info.joints.get(joint.mimic[0])
            if source is None or source.child in groups:
                return None
            base = hold(source)
            if base is None:
                return None
            held[joint.name] = joint.mimic[1] * base + joint.mimic[2]
            return held[joint.name]
        if joint.name in values:
            v = values[joint.name]
        else:
            v = joint.limits[0] if joint.limits is not None else 0.0
        if joint.limits is not None and not (
            joint.limits[0] - 1e-12 <= v <= joint.limits[1] + 1e-12
        ):
            raise ValueError(
                f"finger_values[{joint.name!r}] = {v} is outside the joint's limits {joint.limits}"
            )
        held[joint.name] = v
        return v

    order = [f.name for f in robot.chain._serial_frames]
    links = [lk for lk in order if lk in geoms] + [
        lk for lk in info.links if lk in geoms and lk not in groups
    ]
    for link in links:
        pose = np.eye(4)
        if link in groups:
            carrier = link
        else:
            path = info.path_to_root(link)
            carrier = next((lk for lk in path[1:] if lk in groups), None)
            if carrier is None:
                skipped[link] = "not below a link of the chain"
                continue
            ok = True
            for child in path[: path.index(carrier)][::-1]:
                joint = info.joints[info.parent_joint[child]]
                if joint.type == "fixed":
                    pose = pose @ joint.origin
                    continue
                v = hold(joint) if joint.movable and groups[carrier] == last else None
                if v is None:
                    skipped[link] = f"moves with joint {joint.name!r} ({joint.type}) off the chain"
                    ok = False
                    break
                motion = (
                    homogeneous(pos=v * joint.axis) if joint.type == "prismatic"
                    else homogeneous(rot_axis(joint.axis, v))
                )  # fmt: skip
                pose = pose @ joint.origin @ motion
            if not ok:
                continue
        spec.bodies.append({
            "name": link, "carrier": carrier, "pose": pose, "geoms": geoms[link],
            "world_exempt": groups[carrier] == 0, "group": groups[carrier],
        })  # fmt: skip
    unknown = sorted(set(values) - set(held))
    if unknown:
        raise ValueError(
            f"finger_values names {unknown}, not joints held off the chain of robot "
            f"{robot.name!r}; held joints: {sorted(held)}"
        )
    names = {b["name"] for b in spec.bodies}
    for b in spec.bodies:
        above = next((lk for lk in info.path_to_root(b["name"])[1:] if lk in names), None)
        if above is not None:
            spec.adjacent.add(frozenset((b["name"], above)))
    srdf_file = None
    if srdf_path is not None:
        srdf_file = Path(srdf_path)
        if not srdf_file.is_file():
            raise ValueError(f"SRDF file not found: {str(srdf_file)!r}")
    elif use_srdf:
        srdf_file = _find_srdf(urdf_path, info.name)
    srdf_text = srdf_file.read_bytes() if srdf_file is not None else None
    if srdf_file is not None:
        spec.srdf = _parse_srdf(srdf_file)
    per_link = _per_link(spheres_per_link, [b["name"] for b in spec.bodies])
    for b in spec.bodies:
        b["n"] = per_link.get(b["name"])
    meshes = sorted({str(g.path) for b in spec.bodies for g in b["geoms"] if g.path is not None})
    spec.key = {
        "urdf_sha256": _sha(text),
        "meshes": {_relative(m, urdf_path): file_sha256(m) for m in meshes},
        "srdf_sha256": _sha(srdf_text) if srdf_text is not None else None,
        "chain": order, "held": held, "spheres_per_link": per_link,
    }  # fmt: skip
    spec.info = {
        "urdf": str(urdf_path), "srdf": str(srdf_file) if srdf_file else None,
        "skipped_links": skipped, "held_joints": held,
    }  # fmt: skip
    return spec


def _relative(path: str, urdf_path: Path) -> str:
    """A mesh file relative to the URDF's package folder (the key does not depend on where the
    package is installed)."""
    try:
        return str(Path(path).relative_to(urdf_path.parent.parent.resolve()))
    except ValueError:
        return path


def _per_link(spheres_per_link, names: Sequence[str]) -> dict[str, int]:
    if spheres_per_link is None:
        return {}
    if isinstance(spheres_per_link, Mapping):
        unknown = sorted(set(spheres_per_link) - set(names))
        if unknown:
            raise ValueError(f"spheres_per_link names {unknown}, not bodies: {sorted(names)}")
        out = {str(k): int(v) for k, v in spheres_per_link.items()}
    else:
        out = dict.fromkeys(names, int(spheres_per_link))
    bad = {k: v for k, v in out.items() if v < 1}
    if bad:
        raise ValueError(f"spheres_per_link must be >= 1, got {bad}")
    return out


def _dh_spec(robot, config, tol_m: float) -> _Spec:
    name = robot.source.get("derived_from", robot.name)
    cfg = collision_config(name, config)
    where = f"collision config of DH robot {name!r}"
    sized = cfg.get("dh") or {}
    for col in ("d_mm", "a_mm"):
        if col in sized:
            want = np.asarray(sized[col], dtype=np.float64)
            have = np.asarray(robot.source.get(col, []), dtype=np.float64)
            if want.shape != have.shape or not np.allclose(want, have, atol=1e-9):
                raise ValueError(
                    f"{where} was sized for {col} = {want.tolist()}, robot {robot.name!r} has "
                    f"{have.tolist()}: size its bodies for this table (config=...)"
                )
    groups = _rigid_groups(robot)
    order = list(groups)
    spec = _Spec()
    for frame in order:
        body = cfg["bodies"].get(frame)
        if body is None:
            continue
        centres, radii = [np.zeros((0, 3))], [np.zeros(0)]
        for i, cap in enumerate(body.get("capsules") or ()):
            w = f"{where} body {frame!r} capsule #{i}"
            c, r = capsule_spheres(
                _mm3(cap.get("a_mm"), w),
                _mm3(cap.get("b_mm"), w),
                _positive_mm(cap.get("r_mm"), w),
                tol_m,
            )
            centres.append(c)
            radii.append(r)
        for i, sph in enumerate(body.get("spheres") or ()):
            w = f"{where} body {frame!r} sphere #{i}"
            centres.append(_mm3(sph.get("c_mm"), w)[None])
            radii.append(np.array([_positive_mm(sph.get("r_mm"), w)]))
        c, r = np.concatenate(centres), np.concatenate(radii)
        if not len(r):
            raise ValueError(f"{where}: body {frame!r} has no capsules or spheres")
        exempt = bool(body.get("world_exempt", groups[frame] == 0))
        fit_info = {
            "spheres": len(r), "tol_m": tol_m, "capsules": len(body.get("capsules") or ()),
            "spheres_given": len(body.get("spheres") or ()),
        }  # fmt: skip
        spec.bodies.append({
            "name": frame, "carrier": frame, "pose": np.eye(4), "fit": SphereFit(c, r, fit_info),
            "world_exempt": exempt, "group": groups[frame],
        })  # fmt: skip
    unknown = sorted(set(cfg["bodies"]) - set(order))
    if unknown:
        raise ValueError(f"{where}: bodies {unknown} are not frames of the chain {order}")
    names = [b["name"] for b in spec.bodies]
    for a, b in itertools.pairwise(names):
        spec.adjacent.add(frozenset((a, b)))
    spec.key = {"config": json.loads(json.dumps(cfg, sort_keys=True, default=str)), "chain": order}
    spec.info = {
        "config": "mapping" if isinstance(config, Mapping)
        else str(config or conf_dir() / "collision" / f"{name}.yaml"),
        "skipped_links": {},
    }  # fmt: skip
    return spec


def build_collision_model(
    robot,
    spheres_per_link: int | Mapping[str, int] | None = None,
    finger_values: Mapping[str, float] | None = None,
    srdf_path: str | os.PathLike | None = None,
    tol_m: float = 0.002,
    root: str | os.PathLike | None = None,
    *,
    use_srdf: bool = True,
    sample_srdf_defaults: bool = False,
    pair_samples: int = 10_000,
    seed: int = 0,
    config: str | os.PathLike | Mapping | None = None,
    cache: bool = True,
) -> CollisionModel:
    """The collision model of ``robot`` (see the module doc), from the disk cache when one
    matches.

    Args:
        robot: a `ikml.robot.Robot` from a URDF (``source["kind"] == "urdf"``) or a DH table
            (``"dh"``: bodies from ``conf/collision/<robot name>.yaml`` or ``config``).
        spheres_per_link: spheres per fitted link (an int for all, or ``{link: k}``); None:
            `ikml.collision.spheres.default_sphere_count` (4-12 by size and elongation).
        finger_values: ``{joint: value}`` [rad | m] for the movable joints held past the last
            movable joint of the chain (the fingers); default each joint's lower limit, mimic
            joints following their sources.
        srdf_path: the SRDF whose ``<disable_collisions>`` apply; None: looked up next to the
            URDF's folder (``use_srdf=False``: none, the sampling pass instead).
        sample_srdf_defaults: judge the SRDF's ``reason="Default"`` entries (pairs in contact
            at the default pose, not pairs that can never meet) by the sampling pass instead
            of disabling them. The Panda's link5 / link7 and link5 / hand are such pairs and
            do meet with the wrist folded (exact meshes: in 5-9 % of answers); with the
            default fit their spheres overlap in about a third of random configurations, so
            the default keeps MoveIt's rule until the wrist's fit is tighter.
        tol_m: every surface point of the collision geometry lies within ``tol_m`` of the
            spheres (`ikml.collision.spheres.fit_link`); a capsule's spheres overshoot it by at
            most ``tol_m``.
        root: the artefact root (``<root>/checkpoints/<robot>/collision/<key>.npz``); default
            ``$IKML_ROOT`` or the working directory (conf/paths).
        pair_samples, seed: the sampling pass without an SRDF; ``seed`` also seeds the fits.
        config: a DH robot's collision block (mapping or YAML file) instead of the conf file.
        cache: read and write the cache file.

    Raises:
        ValueError: a robot of another kind, a URDF changed since the robot was built, an
            unknown link or joint in the options, a collision mesh that cannot be found or
            loaded, a DH config sized for another table.
    """
    if not (isinstance(tol_m, int | float) and math.isfinite(tol_m) and tol_m > 0):
        raise ValueError(f"tol_m must be > 0 [m], got {tol_m!r}")
    if int(pair_samples) < 1:
        raise ValueError(f"pair_samples must be >= 1, got {pair_samples}")
    kind = robot.source.get("kind")
    if kind == "urdf":
        spec = _urdf_spec(
            robot, spheres_per_link, finger_values or {}, srdf_path, use_srdf, tol_m, seed
        )
    elif kind == "dh":
        if spheres_per_link is not None or finger_values or srdf_path is not None:
            raise ValueError(
                "a DH robot's collision model comes from its config: spheres_per_link, "
                "finger_values and srdf_path do not apply"
            )
        spec = _dh_spec(robot, config, tol_m)
    else:
        raise ValueError(
            f"robot {robot.name!r} of kind {kind!r}: collision models need a URDF or DH robot"
        )
    key_doc = {
        "format": FORMAT, "kind": kind, "robot": robot.name, "robot_hash": robot.hash,
        "source": {k: robot.source.get(k) for k in ("end_link", "root_link", "fixed_joints")},
        "tol_m": float(tol_m), "use_srdf": bool(use_srdf), "pair_samples": int(pair_samples),
        "sample_srdf_defaults": bool(sample_srdf_defaults),
        "seed": int(seed), **spec.key,
    }  # fmt: skip
    key = _sha(json.dumps(key_doc, sort_keys=True, default=str))
    base = Path(root if root is not None else os.environ.get("IKML_ROOT") or ".")
    path = base / "checkpoints" / _folder_name(robot.name) / "collision" / f"{key[:16]}.npz"
    if cache and path.is_file():
        try:
            model = CollisionModel.load(path)
            if model.info.get("key") == key and model.robot_hash == robot.hash:
                model.info["path"] = str(path)
                return model
            log.warning("collision model %s does not match its key: rebuilt", path)
        except ValueError as exc:
            log.warning("collision model %s unreadable (%s): rebuilt", path, exc)
    model = _build(robot, spec, tol_m, seed, use_srdf, int(pair_samples), key, key_doc,
                   bool(sample_srdf_defaults))  # fmt: skip
    if cache:
        model.save(path)
        model.info["path"] = str(path)
    return model


def _build(robot, spec: _Spec, tol_m, seed, use_srdf, pair_samples, key, key_doc,
           sample_defaults: bool = False) -> CollisionModel:  # fmt: skip
    t0 = time.perf_counter()
    carriers = [c for c in _rigid_groups(robot) if c in {b["carrier"] for b in spec.bodies}]
    centres, radii, owner, bounds_c, bounds_r, fits = [], [], [], [], [], {}
    for i, b in enumerate(spec.bodies):
        fit = b.get("fit") or fit_link(b["geoms"], b.get("n"), tol_m=tol_m, seed=seed + i)
        c = fit.centers_m @ b["pose"][:3, :3].T + b["pose"][:3, 3]  # link -> carrier frame
        centres.append(c)
        radii.append(fit.radii_m)
        owner.append(np.full(len(fit.radii_m), i))
        bc, br = _bounding(c, fit.radii_m)
        bounds_c.append(bc)
        bounds_r.append(br)
        fits[b["name"]] = {"carrier": b["carrier"], **fit.info}
    names = [b["name"] for b in spec.bodies]
    groups = [b["group"] for b in spec.bodies]
    candidates, disabled = [], []
    counts = dict.fromkeys(("same_rigid_body", "adjacent", "srdf", "always", "never"), 0)
    # MoveIt's "Default" entries are pairs in contact at the default pose, not pairs that can
    # never meet (the Panda's link5 / link7 and link5 / hand do meet, wrist folded): with
    # sample_defaults they are left to the sampling pass, like every pair without an SRDF
    sampled_why = ("Default",) if sample_defaults else ()
    srdf = {frozenset((a, b)) for a, b, why in (spec.srdf or ()) if why not in sampled_why}
    default = {frozenset((a, b)) for a, b, why in (spec.srdf or ()) if why in sampled_why}
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            pair = frozenset((names[i], names[j]))
            rule = (
                "same_rigid_body" if groups[i] == groups[j]
                else "adjacent" if pair in spec.adjacent
                else "srdf" if pair in srdf
                else None
            )  # fmt: skip
            if rule is None:
                candidates.append((i, j))
            else:
                counts[rule] += 1
                disabled.append([names[i], names[j], rule])
    n_all = len(names) * (len(names) - 1) // 2
    common = {
        "robot_name": robot.name, "robot_hash": robot.hash, "body_names": names,
        "carriers": carriers,
        "carrier_of_body": [carriers.index(b["carrier"]) for b in spec.bodies],
        "world_exempt": [b["world_exempt"] for b in spec.bodies],
        "link_poses_m": np.array([b["pose"] for b in spec.bodies]).reshape(-1, 4, 4),
        "centers_m": np.concatenate(centres).reshape(-1, 3), "radii_m": np.concatenate(radii),
        "body_of_sphere": np.concatenate(owner).astype(np.int64),
        "bound_centers_m": np.array(bounds_c).reshape(-1, 3), "bound_radii_m": bounds_r,
    }  # fmt: skip
    pairs = np.array(candidates, dtype=np.int64).reshape(-1, 2)
    sampling = None
    sampled = np.array([spec.srdf is None or frozenset((names[i], names[j])) in default
                        for i, j in pairs], dtype=bool)  # fmt: skip
    if sampled.any():
        partial = CollisionModel(**common, pairs=pairs[sampled])
        ever, always = _sample_pairs(partial, robot, pair_samples, seed)
        keep = np.ones(len(pairs), dtype=bool)
        for k, (i, j), e, a in zip(np.flatnonzero(sampled), pairs[sampled], ever, always):
            if not (e and not a):
                rule = "always" if a else "never"
                counts[rule] += 1
                disabled.append([names[i], names[j], rule])
                keep[k] = False
        pairs = pairs[keep]
        sampling = {"samples": pair_samples, "seed": seed, "pairs": int(sampled.sum())}
    counts = {"candidates": n_all, **counts, "checked": len(pairs)}
    info = {
        "key": key, "format": FORMAT, "kind": key_doc["kind"], "options": {
            k: key_doc[k] for k in ("tol_m", "use_srdf", "pair_samples", "seed")
        },
        "spheres_per_link": key_doc.get("spheres_per_link"),
        "srdf_entries": None if spec.srdf is None else len(spec.srdf),
        "pairs": counts, "disabled": disabled, "pair_sampling": sampling, "bodies": fits,
        "build_s": round(time.perf_counter() - t0, 3), **spec.info,
    }  # fmt: skip
    return CollisionModel(**common, pairs=pairs, info=info)
