"""Conservative sphere fits of a link's ``<collision>`` geometry (cuRobo's representation of a
robot: a few spheres per link), numpy float64.

A link's solid (the union of its ``<collision>`` elements: meshes through trimesh, boxes,
cylinders, spheres, capsules, each with its ``<origin>`` and a mesh's ``scale``) is sampled:

- its surface on a grid of spacing ``h = tol_m / 1.15`` (a mesh: rows parallel to each
  triangle's longest edge, so every point of every triangle lies within ``1.12 h < tol_m`` of a
  sample; a box: a grid per face; a cylinder: rings and meridians), plus the mesh vertices;
- its interior on a grid of pitch ``2 tol_m`` (a mesh: ray parity along z, exact for a closed
  mesh; an open one takes its convex hull, a superset, with a warning).

Every sample is then covered exactly. On a working set (the samples' convex hull vertices and a
random subset), k-means of the interior samples gives ``k`` clusters, each cluster's minimal
enclosing ball (Welzl on a growing active set, the radius the largest distance) a sphere, and
shrink passes re-fit each sphere to the samples no other sphere covers (its radius can only
shrink; a sphere left with none is dropped). Then every sample is checked; an uncovered one
joins the working set, the sphere that reaches it with the least growth grows to it, and the
shrink passes run again, until none is left. Sphere and capsule elements are exact already and
kept as they are (a capsule as `capsule_spheres`). So every surface point of the solid lies within
``tol_m`` of the union of spheres (its nearest sample is inside the union), and the interior is
covered at the grid's resolution; `SphereFit.info` states the tightness: the volume ratio
(spheres' union over the solid) and the excess (how far the union's boundary lies outside the
solid: mean and max over samples of the union's surface).

Deterministic: every random choice draws from ``numpy.random.default_rng(seed)``.
"""

from __future__ import annotations

import logging
import math
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ikml.robot.transforms import homogeneous, rot_x, rot_y, rot_z

__all__ = [
    "Geometry",
    "SphereFit",
    "capsule_spheres",
    "default_sphere_count",
    "fit_link",
    "link_geometries",
    "resolve_mesh",
    "union_distance",
]

log = logging.getLogger(__name__)

#: surface spacing = tol / this: the row sampling of a triangle leaves no point farther than
#: sqrt(1 + 1/4) = 1.118 spacings from a sample
_SURFACE_FACTOR = 1.15
_KINDS = ("mesh", "box", "cylinder", "sphere", "capsule")


# ----------------------------------------------------------------------------- the geometry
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


# ----------------------------------------------------------------------------- solids
def _apply(t: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ t[:3, :3].T + t[:3, 3]


def _grid(lo: np.ndarray, hi: np.ndarray, pitch: float) -> np.ndarray:
    """Cell centres of a grid of ``pitch`` over the box [lo, hi] (at least one per axis), shifted
    by an irrational fraction of a cell so that no grid line runs through a mesh edge."""
    axes = []
    for a, b in zip(lo, hi):
        n = max(1, math.ceil((b - a) / pitch))
        step = (b - a) / n
        axes.append(a + (np.arange(n) + 0.5 + 0.01 * (math.sqrt(2) - 1)) * step)
    mesh = np.meshgrid(*axes, indexing="ij")
    return np.stack([m.ravel() for m in mesh], axis=1)


def _ring(radius: float, h: float) -> np.ndarray:
    n = max(3, math.ceil(2 * math.pi * radius / h))
    a = np.arange(n) * (2 * math.pi / n)
    return np.stack([radius * np.cos(a), radius * np.sin(a)], axis=1)


class _Solid:
    """One element as a solid in the link's frame: surface samples, interior samples, an
    inside test and its volume."""

    def __init__(self, geom: Geometry, mesh=None) -> None:
        self.geom = geom
        self.t = geom.origin
        self.inv = np.linalg.inv(geom.origin)
        self.tri: np.ndarray | None = None
        self.closed = True
        if geom.kind == "mesh":
            verts = np.asarray(mesh.vertices, dtype=np.float64) * np.asarray(geom.scale)
            faces = np.asarray(mesh.faces, dtype=np.int64)
            self.vertices = verts
            self.tri = verts[faces]  # (F, 3, 3) in the element frame
            self.closed = bool(mesh.is_watertight)
            self.volume = abs(float(mesh.volume)) * float(np.prod(geom.scale))
            if not self.closed:
                import trimesh

                hull = trimesh.Trimesh(verts).convex_hull
                log.warning(
                    "mesh %s is not closed: its interior is taken as its convex hull's",
                    geom.path,
                )
                self.hull_tri = np.asarray(hull.vertices)[np.asarray(hull.faces)]
                self.volume = float(hull.volume)
        elif geom.kind == "box":
            self.volume = float(np.prod(geom.size))
        elif geom.kind == "cylinder":
            r, length = geom.size
            self.volume = math.pi * r * r * length
        elif geom.kind == "sphere":
            self.volume = 4 / 3 * math.pi * geom.size[0] ** 3
        else:  # capsule
            r, length = geom.size
            self.volume = math.pi * r * r * length + 4 / 3 * math.pi * r**3

    # the element frame
    def _surface_local(self, h: float) -> np.ndarray:
        kind = self.geom.kind
        if kind == "mesh":
            return np.concatenate([self.vertices, _triangle_samples(self.tri, h)])
        if kind == "box":
            half = np.asarray(self.geom.size) / 2
            pts = []
            for axis in range(3):
                u, v = [a for a in range(3) if a != axis]
                gu = np.linspace(-half[u], half[u], max(2, math.ceil(2 * half[u] / h) + 1))
                gv = np.linspace(-half[v], half[v], max(2, math.ceil(2 * half[v] / h) + 1))
                uu, vv = np.meshgrid(gu, gv, indexing="ij")
                for sign in (-1.0, 1.0):
                    p = np.zeros((uu.size, 3))
                    p[:, u], p[:, v], p[:, axis] = uu.ravel(), vv.ravel(), sign * half[axis]
                    pts.append(p)
            return np.concatenate(pts)
        if kind == "cylinder":
            r, length = self.geom.size
            ring = _ring(r, h)
            zs = np.linspace(-length / 2, length / 2, max(2, math.ceil(length / h) + 1))
            side = np.concatenate([np.column_stack([ring, np.full(len(ring), z)]) for z in zs])
            caps = []
            for rho in np.linspace(0.0, r, max(2, math.ceil(r / h) + 1)):
                disc = _ring(rho, h) if rho > 0 else np.zeros((1, 2))
                for z in (-length / 2, length / 2):
                    caps.append(np.column_stack([disc, np.full(len(disc), z)]))
            return np.concatenate([side, *caps])
        raise AssertionError(kind)  # spheres and capsules are fitted exactly

    def surface(self, h: float) -> np.ndarray:
        """(N, 3) samples of the element's surface in the link frame, every surface point within
        ``1.12 h`` of one."""
        return _apply(self.t, self._surface_local(h))

    def interior(self, pitch: float) -> np.ndarray:
        """(M, 3) cell centres of a grid of ``pitch`` that lie inside, in the link frame."""
        kind = self.geom.kind
        if kind == "mesh":
            tri = self.tri if self.closed else self.hull_tri
            lo, hi = tri.reshape(-1, 3).min(0), tri.reshape(-1, 3).max(0)
            return _apply(self.t, _mesh_interior(tri, lo, hi, pitch))
        if kind == "box":
            half = np.asarray(self.geom.size) / 2
            grid = _grid(-half, half, pitch)
        else:  # cylinder
            r, length = self.geom.size
            grid = _grid(np.array([-r, -r, -length / 2]), np.array([r, r, length / 2]), pitch)
            grid = grid[np.einsum("ij,ij->i", grid[:, :2], grid[:, :2]) <= r * r]
        return _apply(self.t, grid)

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(N,) whether each link-frame point lies inside the element (closed)."""
        p = _apply(self.inv, points)
        kind = self.geom.kind
        if kind == "mesh":
            return _winding(p, self.tri if self.closed else self.hull_tri) > 0.5
        if kind == "box":
            return np.all(np.abs(p) <= np.asarray(self.geom.size) / 2 + 1e-12, axis=1)
        if kind == "cylinder":
            r, length = self.geom.size
            return (np.einsum("ij,ij->i", p[:, :2], p[:, :2]) <= r * r + 1e-12) & (
                np.abs(p[:, 2]) <= length / 2 + 1e-12
            )
        if kind == "sphere":
            return np.linalg.norm(p, axis=1) <= self.geom.size[0] + 1e-12
        r, length = self.geom.size  # capsule
        z = np.clip(p[:, 2], -length / 2, length / 2)
        return np.linalg.norm(p - np.column_stack([0 * z, 0 * z, z]), axis=1) <= r + 1e-12

    def exact_spheres(self, tol_m: float) -> tuple[np.ndarray, np.ndarray]:
        """A sphere element as itself, a capsule as `capsule_spheres` (link frame)."""
        if self.geom.kind == "sphere":
            return self.t[None, :3, 3].copy(), np.array([self.geom.size[0]])
        r, length = self.geom.size
        a = _apply(self.t, np.array([[0.0, 0.0, -length / 2]]))[0]
        b = _apply(self.t, np.array([[0.0, 0.0, length / 2]]))[0]
        return capsule_spheres(a, b, r, tol_m)


def _triangle_samples(tri: np.ndarray, h: float) -> np.ndarray:
    """Samples of triangles (F, 3, 3): rows parallel to each one's longest edge AB, ``<= h``
    apart, each row sampled ``<= h`` apart (angles at A and B are acute, so the strip between two
    rows projects into the longer one: every point within sqrt(1.25) h of a sample)."""
    e = np.stack([tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 1], tri[:, 0] - tri[:, 2]], 1)
    longest = np.argmax(np.linalg.norm(e, axis=2), axis=1)
    idx = np.arange(len(tri))
    a = tri[idx, longest]
    b = tri[idx, (longest + 1) % 3]
    c = tri[idx, (longest + 2) % 3]
    ab = b - a
    length = np.linalg.norm(ab, axis=1)
    area2 = np.linalg.norm(np.cross(ab, c - a), axis=1)
    height = np.divide(area2, length, out=np.zeros_like(area2), where=length > 0)
    n_rows = np.maximum(1, np.ceil(height / h)).astype(np.int64)  # rows 0..n_rows (apex last)
    tri_of_row = np.repeat(idx, n_rows + 1)
    row = np.arange(len(tri_of_row)) - np.repeat(np.cumsum(n_rows + 1) - (n_rows + 1), n_rows + 1)
    v = row / n_rows[tri_of_row]
    n_pts = np.maximum(1, np.ceil((1 - v) * length[tri_of_row] / h)).astype(np.int64)
    row_of_pt = np.repeat(np.arange(len(v)), n_pts + 1)
    k = np.arange(len(row_of_pt)) - np.repeat(np.cumsum(n_pts + 1) - (n_pts + 1), n_pts + 1)
    u = k / n_pts[row_of_pt]
    t = tri_of_row[row_of_pt]
    vv = v[row_of_pt][:, None]
    start = (1 - vv) * a[t] + vv * c[t]
    return start + (u[:, None] * (1 - vv)) * ab[t]


def _mesh_interior(tri: np.ndarray, lo: np.ndarray, hi: np.ndarray, pitch: float) -> np.ndarray:
    """The cell centres of a grid over [lo, hi] inside a closed mesh: parity of the crossings of
    a ray along z through each column (grid shifted off the mesh's edges)."""
    grid = _grid(lo, hi, pitch)
    if len(grid) == 0:
        return grid
    xs, ys = np.unique(grid[:, 0]), np.unique(grid[:, 1])
    nx, ny = len(xs), len(ys)
    # candidate (triangle, column) pairs: the columns inside each triangle's xy bounding box
    tmin, tmax = tri[:, :, :2].min(1), tri[:, :, :2].max(1)
    ix0, ix1 = np.searchsorted(xs, tmin[:, 0]), np.searchsorted(xs, tmax[:, 0], side="right")
    iy0, iy1 = np.searchsorted(ys, tmin[:, 1]), np.searchsorted(ys, tmax[:, 1], side="right")
    cx, cy = np.maximum(ix1 - ix0, 0), np.maximum(iy1 - iy0, 0)
    counts = cx * cy
    f = np.repeat(np.arange(len(tri)), counts)
    if len(f) == 0:
        return grid[:0]
    local = np.arange(len(f)) - np.repeat(np.cumsum(counts) - counts, counts)
    gx = ix0[f] + local // np.maximum(cy[f], 1)
    gy = iy0[f] + local % np.maximum(cy[f], 1)
    px, py = xs[gx], ys[gy]
    p0, p1, p2 = tri[f, 0], tri[f, 1], tri[f, 2]
    d = (p1[:, 0] - p0[:, 0]) * (p2[:, 1] - p0[:, 1]) - (p2[:, 0] - p0[:, 0]) * (
        p1[:, 1] - p0[:, 1]
    )
    ok = np.abs(d) > 1e-300
    safe = np.where(ok, d, 1.0)
    w1 = ((px - p0[:, 0]) * (p2[:, 1] - p0[:, 1]) - (p2[:, 0] - p0[:, 0]) * (py - p0[:, 1])) / safe
    w2 = ((p1[:, 0] - p0[:, 0]) * (py - p0[:, 1]) - (px - p0[:, 0]) * (p1[:, 1] - p0[:, 1])) / safe
    hit = ok & (w1 >= 0) & (w2 >= 0) & (w1 + w2 <= 1)
    z_hit = (1 - w1 - w2) * p0[:, 2] + w1 * p1[:, 2] + w2 * p2[:, 2]
    col = (gx * ny + gy)[hit]
    z_hit = z_hit[hit]
    # crossings below each grid point, per column: sort by (column, z) and search
    zspan = max(hi[2] - lo[2], pitch) * 4
    z0 = lo[2] - zspan
    key_hit = col + (z_hit - z0) / (zspan * 2)
    order = np.argsort(key_hit, kind="stable")
    key_hit = key_hit[order]
    start = np.searchsorted(key_hit, np.arange(nx * ny, dtype=np.float64))
    gi = np.searchsorted(xs, grid[:, 0])
    gj = np.searchsorted(ys, grid[:, 1])
    gcol = gi * ny + gj
    below = np.searchsorted(key_hit, gcol + (grid[:, 2] - z0) / (zspan * 2)) - start[gcol]
    return grid[below % 2 == 1]


def _winding(points: np.ndarray, tri: np.ndarray, chunk: int = 1 << 21) -> np.ndarray:
    """Generalised winding number of a closed triangle mesh at points (N, 3): 1 inside, 0
    outside (Jacobson et al. 2013, the triangles' solid angles summed)."""
    out = np.empty(len(points))
    step = max(1, chunk // max(1, len(tri)))
    for s in range(0, len(points), step):
        p = points[s : s + step, None, None, :]
        v = tri[None] - p  # (n, F, 3, 3)
        a, b, c = v[:, :, 0], v[:, :, 1], v[:, :, 2]
        la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
        det = np.einsum("nfi,nfi->nf", a, np.cross(b, c))
        dot = lambda x, y: np.einsum("nfi,nfi->nf", x, y)  # noqa: E731
        den = la * lb * lc + dot(a, b) * lc + dot(b, c) * la + dot(c, a) * lb
        out[s : s + step] = np.arctan2(det, den).sum(1) / (2 * math.pi)
    return out


# ----------------------------------------------------------------------------- spheres
def union_distance(points: np.ndarray, centers: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """(N,) signed distance of each point to the union of spheres [m]: min_j |p - c_j| - r_j
    (<= 0 inside)."""
    points = np.asarray(points, dtype=np.float64)
    out = np.full(len(points), np.inf)
    for s in range(0, len(points), 65536):
        p = points[s : s + 65536]
        d = np.linalg.norm(p[:, None, :] - centers[None], axis=2) - radii[None]
        out[s : s + 65536] = d.min(1) if len(radii) else np.inf
    return out


def capsule_spheres(
    a: Sequence[float], b: Sequence[float], radius_m: float, tol_m: float = 0.002
) -> tuple[np.ndarray, np.ndarray]:
    """Spheres covering the capsule of ``radius_m`` around the segment a-b [m] EXACTLY, with an
    overshoot of at most ``tol_m``: centres along the segment ``s`` apart with
    ``s <= min(radius / 2, 2 sqrt(2 r tol + tol^2))``, radii ``sqrt(r^2 + (s/2)^2) <= r + tol``
    (every point of the cylinder part is within s/2 axially of a centre).

    Returns:
        centres (k, 3) [m], radii (k,) [m].
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    r = float(radius_m)
    if not (r > 0 and tol_m > 0):
        raise ValueError(f"capsule radius and tol_m must be > 0, got {radius_m}, {tol_m}")
    length = float(np.linalg.norm(b - a))
    s_max = min(r / 2, 2 * math.sqrt(2 * r * tol_m + tol_m * tol_m))
    n = max(1, math.ceil(length / s_max)) + 1 if length > 0 else 1
    s = length / (n - 1) if n > 1 else 0.0
    t = np.linspace(0.0, 1.0, n)[:, None]
    return a + t * (b - a), np.full(n, math.sqrt(r * r + (s / 2) ** 2))


def default_sphere_count(points: np.ndarray) -> int:
    """Spheres for a link whose samples are ``points`` (N, 3): by its principal extents
    e1 >= e2 >= e3 (e3 at least 0.15 e1), ``ceil(1.5 (e1 + e2) / e3)`` clipped to [4, 12] (a
    compact link 4, an elongated or flat one more); links under 6 cm long [2, 6]."""
    if len(points) < 2:
        return 1
    centred = points - points.mean(0)
    _, _, vt = np.linalg.svd(centred[:: max(1, len(points) // 20000)], full_matrices=False)
    proj = centred @ vt.T
    ext = np.sort(proj.max(0) - proj.min(0))[::-1]
    e3 = max(ext[2], 0.15 * ext[0], 1e-6)
    k = math.ceil(1.5 * (ext[0] + ext[1]) / e3)
    lo, hi = (2, 6) if ext[0] < 0.06 else (4, 12)
    return int(min(max(k, lo), hi))


def _sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _dot(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _ball_through(pts: list) -> tuple[np.ndarray, float]:
    """Centre and squared radius of the smallest ball with the 1-4 points (3-tuples) on its
    boundary: the circumcentre within their affine hull (least squares when degenerate). Plain
    float arithmetic: it runs once per step of Welzl's recursion."""
    p0 = pts[0]
    if len(pts) == 1:
        return np.array(p0, dtype=np.float64), 0.0
    a = _sub(pts[1], p0)
    if len(pts) == 2:
        return np.array([p0[i] + 0.5 * a[i] for i in range(3)]), 0.25 * _dot(a, a)
    b = _sub(pts[2], p0)
    aa, bb = _dot(a, a), _dot(b, b)
    if len(pts) == 3:
        n = _cross(a, b)
        den = 2.0 * _dot(n, n)
        if den > 1e-24 * aa * bb:
            u, v = _cross(b, n), _cross(n, a)
            off = [(aa * u[i] + bb * v[i]) / den for i in range(3)]
            return np.array([p0[i] + off[i] for i in range(3)]), _dot(off, off)
    else:
        c = _sub(pts[3], p0)
        cc = _dot(c, c)
        bxc, cxa, axb = _cross(b, c), _cross(c, a), _cross(a, b)
        det = _dot(a, bxc)
        if abs(det) > 1e-12 * math.sqrt(aa * bb * cc):
            off = [(aa * bxc[i] + bb * cxa[i] + cc * axb[i]) / (2.0 * det) for i in range(3)]
            return np.array([p0[i] + off[i] for i in range(3)]), _dot(off, off)
    arr = np.array(pts, dtype=np.float64)
    m = arr[1:] - arr[0]
    y = np.linalg.lstsq(m @ m.T, 0.5 * np.einsum("ij,ij->i", m, m), rcond=None)[0]
    centre = arr[0] + y @ m
    return centre, float(np.max(np.sum((arr - centre) ** 2, axis=1)))


def _welzl(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Minimal enclosing ball of a few points (move-to-front Welzl, the scan for the next
    violator vectorised): centre, radius."""
    pts = np.array(points, dtype=np.float64)
    eps = 1e-12 * (1.0 + float(np.abs(pts).max()))

    def mtf(n: int, boundary: list[np.ndarray]) -> tuple[np.ndarray, float]:
        if boundary:
            c, r2 = _ball_through(boundary)
        else:
            c, r2 = pts[0].copy(), 0.0
        if len(boundary) == 4:
            return c, r2
        i = 0
        while i < n:
            d2 = np.sum((pts[i:n] - c) ** 2, axis=1)
            bad = np.flatnonzero(d2 > r2 + eps * (1.0 + math.sqrt(r2)))
            if len(bad) == 0:
                break
            j = i + int(bad[0])
            p = pts[j].copy()
            c, r2 = mtf(j, [*boundary, tuple(p.tolist())])
            pts[1 : j + 1] = pts[0:j].copy()  # move to front
            pts[0] = p
            i = j + 1
        return c, r2

    c, r2 = mtf(len(pts), [])
    return c, math.sqrt(r2)


def _min_ball(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Minimal enclosing ball of many points: Welzl on an active set grown by the farthest
    violators; the returned radius is the exact largest distance from the returned centre."""
    if len(points) == 1:
        return points[0].copy(), 0.0
    c = 0.5 * (points.min(0) + points.max(0))
    d = np.linalg.norm(points - c, axis=1)
    active = set(_farthest(d, 24).tolist())
    for _ in range(50):
        c, r = _welzl(points[sorted(active)])
        d = np.linalg.norm(points - c, axis=1)
        worst = _farthest(d, 16)
        new = [int(i) for i in worst if d[i] > r * (1 + 1e-9) + 1e-12 and i not in active]
        if not new:
            break
        active.update(new)
    return c, float(d.max())


def _farthest(d: np.ndarray, n: int) -> np.ndarray:
    if len(d) <= n:
        return np.arange(len(d))
    return np.argpartition(-d, n)[:n]


def _kmeans(points: np.ndarray, k: int, rng: np.random.Generator, iters: int = 25) -> np.ndarray:
    """Lloyd's k-means with k-means++ seeding from ``rng``: the k centres (k, 3)."""
    if len(points) <= k:
        return points.copy()
    sub = points[rng.choice(len(points), size=min(len(points), 6000), replace=False)]
    centres = [sub[rng.integers(len(sub))]]
    d2 = np.sum((sub - centres[0]) ** 2, axis=1)
    for _ in range(1, k):
        total = d2.sum()
        i = rng.choice(len(sub), p=d2 / total) if total > 0 else rng.integers(len(sub))
        centres.append(sub[i])
        d2 = np.minimum(d2, np.sum((sub - sub[i]) ** 2, axis=1))
    c = np.array(centres)
    for _ in range(iters):
        lab = np.argmin(((sub[:, None, :] - c[None]) ** 2).sum(2), axis=1)
        new = np.array([sub[lab == j].mean(0) if np.any(lab == j) else c[j] for j in range(k)])
        if np.allclose(new, c, atol=1e-9):
            break
        c = new
    return c


def _shrink(
    points: np.ndarray, c: np.ndarray, r: np.ndarray, rounds: int
) -> tuple[np.ndarray, np.ndarray]:
    """Shrink passes over spheres (c, r) that cover ``points``: each sphere in turn (the largest
    first) becomes the minimal ball of the points no other sphere covers, which lie inside it,
    so its radius never grows and coverage holds at every step; a sphere left with no such
    point is dropped."""
    c, r = c.copy(), r.copy()
    inside = np.linalg.norm(points[:, None, :] - c[None], axis=2) <= r[None] * (1 + 1e-12)
    for _ in range(rounds):
        changed = False
        for j in np.argsort(-r):
            if r[j] < 0:
                continue
            need = points[inside.sum(1) - inside[:, j] == 0]
            if len(need) == 0:
                r[j] = -1.0
                inside[:, j] = False
                changed = True
                continue
            cj, rj = _min_ball(need)
            if rj < r[j] * (1 - 1e-6):
                c[j], r[j] = cj, rj
                inside[:, j] = np.linalg.norm(points - cj, axis=1) <= rj * (1 + 1e-12)
                changed = True
        if not changed:
            break
    keep = r >= 0
    return c[keep], r[keep]


def _fit_points(
    points: np.ndarray, interior: np.ndarray, k: int, rng: np.random.Generator, rounds: int
) -> tuple[np.ndarray, np.ndarray]:
    """At most k spheres covering every point (N, 3) exactly.

    On a working set (the points' convex hull vertices and a random subset of 4000): k-means
    of the interior samples (of the working set when the solid is too thin to have any),
    the minimal ball of each cluster, shrink passes (`_shrink`). Then every point is checked:
    the uncovered ones join the working set, the sphere that reaches each with the least growth
    grows to it, and the shrink passes run again, until none is left."""
    from scipy.spatial import ConvexHull, QhullError

    k = max(1, min(k, len(points)))
    try:
        hull = ConvexHull(points).vertices if len(points) > 4 else np.arange(len(points))
    except QhullError:  # flat or degenerate point sets
        hull = np.arange(min(len(points), 64))
    pick = rng.choice(len(points), size=min(len(points), 4000), replace=False)
    work = points[np.unique(np.concatenate([hull, pick]))]
    centres = _kmeans(interior if len(interior) >= 4 * k else work, k, rng)
    lab = np.argmin(((work[:, None, :] - centres[None]) ** 2).sum(2), axis=1)
    balls = [_min_ball(work[lab == j]) for j in range(k) if np.any(lab == j)]
    c = np.array([ball[0] for ball in balls])
    r = np.array([ball[1] for ball in balls])
    c, r = _shrink(work, c, r, rounds)
    for _ in range(20):
        d = np.linalg.norm(points[:, None, :] - c[None], axis=2) - r[None]  # (N, k)
        out = d.min(1) > 0
        if not out.any():
            break
        grow = np.argmin(d[out], axis=1)
        for j in np.unique(grow):
            r[j] += float(d[out][grow == j, j].max())
        work = np.concatenate([work, points[out]])
        c, r = _shrink(work, c, r, rounds)
    d = np.linalg.norm(points[:, None, :] - c[None], axis=2) - r[None]
    worst = float(d.min(1).max())
    if worst > 0:  # not reached in practice: cover exactly all the same
        r = r + worst
    return c, r + 1e-9


@dataclass(frozen=True, eq=False)
class SphereFit:
    """Spheres covering a link's collision geometry, in the link's frame.

    Attributes:
        centers_m: (k, 3) [m].
        radii_m: (k,) [m].
        info: JSON-able numbers: ``spheres``, ``tol_m``, ``surface_samples``,
            ``interior_samples``, ``volume_solid_m3`` (sum of the elements' volumes: overlaps
            count twice), ``volume_union_m3`` (Monte Carlo), ``volume_ratio``,
            ``excess_mean_m`` / ``excess_max_m`` (over samples of the union's boundary: their
            distance outside the solid, 0 inside), ``kinds``.
    """

    centers_m: np.ndarray
    radii_m: np.ndarray
    info: dict = field(default_factory=dict)


def _load_mesh(geom: Geometry):
    from ikml.extras import require

    trimesh = require("trimesh", "collision", "ikml.collision (mesh collision geometry)")
    try:
        mesh = trimesh.load(geom.path, force="mesh")
    except Exception as exc:  # trimesh raises assorted loader errors
        raise ValueError(f"collision mesh {geom.path} does not load: {exc}") from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"collision mesh {geom.path} has no triangles")
    return mesh


def fit_link(
    geoms: Sequence[Geometry],
    n_spheres: int | None = None,
    tol_m: float = 0.002,
    seed: int = 0,
    rounds: int = 2,
    metrics: bool = True,
) -> SphereFit:
    """Conservative spheres of one link's collision elements (see the module doc).

    Args:
        geoms: the link's elements (`link_geometries`), in the link frame.
        n_spheres: spheres for the fitted (non-sphere, non-capsule) elements; None:
            `default_sphere_count`. Sphere and capsule elements add their own exact spheres.
        tol_m: every surface point of the solid lies within ``tol_m`` of the union [m]; the
            interior grid's pitch is ``2 tol_m``.
        seed: of the k-means seeding and the Monte Carlo metrics.
        rounds: shrink passes.
        metrics: compute the tightness numbers of ``info`` (volume ratio, excess).
    """
    if not tol_m > 0:
        raise ValueError(f"tol_m must be > 0, got {tol_m}")
    if n_spheres is not None and int(n_spheres) < 1:
        raise ValueError(f"n_spheres must be >= 1, got {n_spheres}")
    rng = np.random.default_rng(seed)
    solids = [_Solid(g, _load_mesh(g) if g.kind == "mesh" else None) for g in geoms]
    exact_c, exact_r = [np.zeros((0, 3))], [np.zeros(0)]
    fitted = []
    for s in solids:
        if s.geom.kind in ("sphere", "capsule"):
            c, r = s.exact_spheres(tol_m)
            exact_c.append(c)
            exact_r.append(r)
        else:
            fitted.append(s)
    ec, er = np.concatenate(exact_c), np.concatenate(exact_r)
    h = tol_m / _SURFACE_FACTOR
    surface = np.concatenate([s.surface(h) for s in fitted]) if fitted else np.zeros((0, 3))
    interior = (
        np.concatenate([s.interior(2 * tol_m) for s in fitted]) if fitted else np.zeros((0, 3))
    )
    points = np.concatenate([surface, interior])
    if len(er) and len(points):
        points = points[union_distance(points, ec, er) > 0]
    centres, radii = ec, er
    k = 0
    if len(points):
        k = int(n_spheres) if n_spheres is not None else default_sphere_count(points)
        inner = interior if len(er) == 0 else interior[union_distance(interior, ec, er) > 0]
        c, r = _fit_points(points, inner, k, rng, rounds)
        centres, radii = np.concatenate([ec, c]), np.concatenate([er, r])
    info = {
        "spheres": len(radii),
        "fitted_spheres_asked": k,
        "tol_m": tol_m,
        "surface_samples": len(surface),
        "interior_samples": len(interior),
        "kinds": [g.kind for g in geoms],
    }
    if metrics:
        info.update(_tightness(solids, centres, radii, h, rng))
    return SphereFit(centres, radii, info)


def _tightness(
    solids: list[_Solid], centres: np.ndarray, radii: np.ndarray, h: float,
    rng: np.random.Generator, n_mc: int = 100_000, per_sphere: int = 200,
) -> dict:  # fmt: skip
    """Volume ratio (union of spheres / solid) and excess of the union's boundary outside the
    solid."""

    def inside(p: np.ndarray) -> np.ndarray:
        out = np.zeros(len(p), bool)
        for s in solids:
            out |= s.contains(p)
        return out

    v_solid = float(sum(s.volume for s in solids))
    lo, hi = (centres - radii[:, None]).min(0), (centres + radii[:, None]).max(0)
    mc = lo + rng.random((n_mc, 3)) * (hi - lo)
    v_union = float(np.mean(union_distance(mc, centres, radii) <= 0) * np.prod(hi - lo))
    # samples of the union's boundary: Fibonacci points on each sphere, kept where no other
    # sphere contains them
    i = np.arange(per_sphere) + 0.5
    phi = np.arccos(1 - 2 * i / per_sphere)
    theta = math.pi * (1 + 5**0.5) * i
    unit = np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], 1)
    bound = (centres[:, None, :] + radii[:, None, None] * unit[None]).reshape(-1, 3)
    own = np.repeat(np.arange(len(radii)), per_sphere)
    d = np.linalg.norm(bound[:, None, :] - centres[None], axis=2) - radii[None]
    d[np.arange(len(bound)), own] = np.inf
    bound = bound[d.min(1) > 1e-9]
    excess = np.zeros(len(bound))
    out = ~inside(bound)
    if out.any():
        from scipy.spatial import cKDTree

        surf = np.concatenate([_surface_for_distance(s, h) for s in solids])
        excess[out] = cKDTree(surf).query(bound[out])[0]
    return {
        "volume_solid_m3": v_solid,
        "volume_union_m3": v_union,
        "volume_ratio": v_union / v_solid if v_solid > 0 else math.inf,
        "excess_mean_m": float(excess.mean()) if len(excess) else 0.0,
        "excess_max_m": float(excess.max()) if len(excess) else 0.0,
    }


def _surface_for_distance(s: _Solid, h: float) -> np.ndarray:
    if s.geom.kind in ("mesh", "box", "cylinder"):
        return s.surface(h)
    if s.geom.kind == "sphere":
        c, r = s.exact_spheres(h)
    else:  # a capsule: the union of its radius-r balls along the segment
        c, _ = s.exact_spheres(h)
        r = np.full(len(c), s.geom.size[0])
    unit = np.random.default_rng(0).normal(size=(2000, 3))
    unit /= np.linalg.norm(unit, axis=1, keepdims=True)
    return (c[:, None, :] + r[:, None, None] * unit[None]).reshape(-1, 3)
