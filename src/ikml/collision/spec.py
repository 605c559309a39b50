"""What a collision model is built from (`Spec`), and a URDF robot's spec: its links'
``<collision>`` geometry on the chain frames that carry them (`ikml.collision.model` says which
links are bodies), the finger joints held off the chain, the adjacent links, the SRDF, and the
cache key's ingredients (the URDF's, meshes' and SRDF's digests).
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from ikml.collision.geometry import link_geometries
from ikml.collision.srdf import find_srdf, parse_srdf
from ikml.files import file_sha256
from ikml.robot.transforms import homogeneous, rot_axis

__all__ = ["Spec", "rigid_groups", "sha256_hex", "urdf_spec"]


def sha256_hex(data: bytes | str) -> str:
    return hashlib.sha256(data.encode() if isinstance(data, str) else data).hexdigest()


def rigid_groups(robot) -> dict[str, int]:
    """Chain frame -> index of its rigid body (increments at every movable joint)."""
    out, g = {}, 0
    for i, frame in enumerate(robot.chain._serial_frames):
        if i > 0 and frame.joint.joint_type != "fixed":
            g += 1
        out[frame.name] = g
    return out


class Spec:
    """What a model is built from: bodies (name, carrier, link pose, fitter), adjacency, SRDF,
    and the key's ingredients."""

    def __init__(self) -> None:
        self.bodies: list[dict] = []
        self.adjacent: set[frozenset[str]] = set()
        self.srdf: list[tuple[str, str, str]] | None = None
        self.key: dict = {}
        self.info: dict = {}


def urdf_spec(
    robot, spheres_per_link, finger_values: Mapping[str, float], srdf_path, use_srdf: bool,
    tol_m: float, seed: int,
) -> Spec:  # fmt: skip
    from ikml.robot.urdf import parse_urdf

    src = robot.source
    urdf_path = Path(src["path"])
    if not urdf_path.is_file():
        raise ValueError(f"robot {robot.name!r}: its URDF {str(urdf_path)!r} is gone")
    text = urdf_path.read_text()
    if src.get("urdf_sha256") and sha256_hex(text) != src["urdf_sha256"]:
        raise ValueError(
            f"robot {robot.name!r}: its URDF {str(urdf_path)!r} changed since the robot was "
            f"built; build the robot again (ikml.load_robot / from_urdf), then its collision model"
        )
    info = parse_urdf(text)
    geoms = link_geometries(text, urdf_path)
    groups = rigid_groups(robot)
    last = max(groups.values())
    spec = Spec()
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
        srdf_file = find_srdf(urdf_path, info.name)
    srdf_text = srdf_file.read_bytes() if srdf_file is not None else None
    if srdf_file is not None:
        spec.srdf = parse_srdf(srdf_file)
    per_link = _per_link(spheres_per_link, [b["name"] for b in spec.bodies])
    for b in spec.bodies:
        b["n"] = per_link.get(b["name"])
    meshes = sorted({str(g.path) for b in spec.bodies for g in b["geoms"] if g.path is not None})
    spec.key = {
        "urdf_sha256": sha256_hex(text),
        "meshes": {_relative(m, urdf_path): file_sha256(m) for m in meshes},
        "srdf_sha256": sha256_hex(srdf_text) if srdf_text is not None else None,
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
