"""A URDF link's ``<collision>`` elements as data (`Geometry`: meshes, boxes, cylinders,
spheres, capsules, each with its ``<origin>`` and a mesh's ``scale``), the rule that resolves a
mesh reference inside the URDF's package folder, and loading a mesh (trimesh: the
``[collision]`` extra).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ikml.robot.transforms import homogeneous, rot_x, rot_y, rot_z

__all__ = ["Geometry", "link_geometries", "load_mesh", "resolve_mesh"]

_KINDS = ("mesh", "box", "cylinder", "sphere", "capsule")


@dataclass(frozen=True, eq=False)
class Geometry:
    """One ``<collision>`` element of a link, in the link's frame.

    Attributes:
        kind: ``"mesh"``, ``"box"``, ``"cylinder"``, ``"sphere"`` or ``"capsule"``.
        origin: (4, 4) the element's frame in the link's frame [m] (``<origin xyz rpy>``).
        size: box: full extents (x, y, z) [m]; cylinder and capsule: (radius, length) [m], the
            axis along the element's z (a capsule's length between its two centres); sphere:
            (radius,) [m]; mesh: ().
        path: the mesh file (resolved inside the URDF's package folder), None otherwise.
        scale: (3,) the mesh's ``scale``.
    """

    kind: str
    origin: np.ndarray
    size: tuple[float, ...] = ()
    path: Path | None = None
    scale: tuple[float, float, float] = (1.0, 1.0, 1.0)


def resolve_mesh(filename: str, urdf_path: Path) -> Path | None:
    """A URDF mesh reference (``package://pkg/meshes/a.stl``, ``file://…``, relative) as a file
    inside the URDF's package folder (the URDF's folder or its parent), else None: a name from a
    file must not reach outside its folder (the viewer's meshes use this rule too)."""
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
    # package://<pkg>/<path inside pkg>: the package's folder may be an ancestor of the URDF's
    if filename.startswith("package://"):
        parts = Path(filename[len("package://") :]).parts
        for depth in range(1, len(parts)):
            cand = (urdf_path.parent.parent / Path(*parts[depth:])).resolve()
            if cand.is_file() and cand.is_relative_to(root):
                return cand
    return None


def _numbers(text: str | None, n: int, where: str, default: str | None = None) -> list[float]:
    raw = default if text is None else text
    if raw is None:
        raise ValueError(f"{where}: missing")
    try:
        values = [float(v) for v in raw.split()]
    except ValueError:
        raise ValueError(f"{where}: expected {n} numbers, got {raw!r}") from None
    if n == 3 and len(values) == 1:  # a scalar mesh scale
        values = values * 3
    if len(values) != n or not all(math.isfinite(v) for v in values):
        raise ValueError(f"{where}: expected {n} finite numbers, got {raw!r}")
    return values


def _origin(el: ET.Element | None, where: str) -> np.ndarray:
    if el is None:
        return np.eye(4)
    xyz = _numbers(el.get("xyz"), 3, f"{where} <origin xyz>", "0 0 0")
    r, p, y = _numbers(el.get("rpy"), 3, f"{where} <origin rpy>", "0 0 0")
    return homogeneous(rot_z(y) @ rot_y(p) @ rot_x(r), xyz)


def link_geometries(urdf_text: str | bytes, urdf_path: str | Path) -> dict[str, list[Geometry]]:
    """The ``<collision>`` elements of every link of a URDF (links without any are absent).

    Raises:
        ValueError: a geometry of an unknown kind, a malformed number, a non-positive size, or a
            mesh file that is not inside the URDF's package folder (a link's collision geometry
            is never silently dropped: the spheres must cover it).
    """
    urdf_path = Path(urdf_path)
    root = ET.fromstring(urdf_text)
    out: dict[str, list[Geometry]] = {}
    for link in root.findall("link"):
        name = link.get("name") or ""
        geoms: list[Geometry] = []
        for i, col in enumerate(link.findall("collision")):
            where = f"link {name!r} <collision> #{i}"
            geom_el = col.find("geometry")
            shapes = [] if geom_el is None else list(geom_el)
            if len(shapes) != 1:
                raise ValueError(f"{where}: expected one shape in <geometry>, got {len(shapes)}")
            shape = shapes[0]
            origin = _origin(col.find("origin"), where)
            kind = shape.tag
            if kind == "box":
                size = tuple(_numbers(shape.get("size"), 3, f"{where} <box size>"))
            elif kind in ("cylinder", "capsule"):
                size = (
                    _numbers(shape.get("radius"), 1, f"{where} <{kind} radius>")[0],
                    _numbers(shape.get("length"), 1, f"{where} <{kind} length>")[0],
                )
            elif kind == "sphere":
                size = (_numbers(shape.get("radius"), 1, f"{where} <sphere radius>")[0],)
            elif kind == "mesh":
                ref = shape.get("filename") or ""
                path = resolve_mesh(ref, urdf_path)
                if path is None:
                    raise ValueError(
                        f"{where}: mesh {ref!r} is not a file inside {urdf_path.parent.parent}"
                    )
                scale = tuple(_numbers(shape.get("scale"), 3, f"{where} <mesh scale>", "1 1 1"))
                if not all(s > 0 for s in scale):
                    raise ValueError(f"{where}: mesh scale must be positive, got {scale}")
                geoms.append(Geometry("mesh", origin, (), path, scale))  # type: ignore[arg-type]
                continue
            else:
                raise ValueError(f"{where}: unknown geometry <{kind}>; known: {list(_KINDS)}")
            if not all(s > 0 for s in size) and not (kind == "capsule" and size[0] > 0):
                raise ValueError(f"{where}: <{kind}> sizes must be positive, got {size}")
            geoms.append(Geometry(kind, origin, size))
        if geoms:
            out[name] = geoms
    return out


def load_mesh(geom: Geometry):
    from ikml.extras import require

    trimesh = require("trimesh", "collision", "ikml.collision (mesh collision geometry)")
    try:
        mesh = trimesh.load(geom.path, force="mesh")
    except Exception as exc:  # trimesh raises assorted loader errors
        raise ValueError(f"collision mesh {geom.path} does not load: {exc}") from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"collision mesh {geom.path} has no triangles")
    return mesh
