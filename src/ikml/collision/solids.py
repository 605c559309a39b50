"""A ``<collision>`` element as a solid in its link's frame (`Solid`): surface samples on a grid
of spacing ``h`` (a mesh: rows parallel to each triangle's longest edge, plus its vertices; a box:
a grid per face; a cylinder: rings and meridians), interior samples on a grid (a mesh: ray parity
along z, exact for a closed mesh; an open one takes its convex hull, with a warning), an inside
test (a mesh: its generalised winding number) and its volume. numpy float64.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from ikml.collision.geometry import Geometry

__all__ = ["Solid", "transform_points"]

log = logging.getLogger(__name__)


def transform_points(t: np.ndarray, points: np.ndarray) -> np.ndarray:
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


class Solid:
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
        return transform_points(self.t, self._surface_local(h))

    def interior(self, pitch: float) -> np.ndarray:
        """(M, 3) cell centres of a grid of ``pitch`` that lie inside, in the link frame."""
        kind = self.geom.kind
        if kind == "mesh":
            tri = self.tri if self.closed else self.hull_tri
            lo, hi = tri.reshape(-1, 3).min(0), tri.reshape(-1, 3).max(0)
            return transform_points(self.t, _mesh_interior(tri, lo, hi, pitch))
        if kind == "box":
            half = np.asarray(self.geom.size) / 2
            grid = _grid(-half, half, pitch)
        else:  # cylinder
            r, length = self.geom.size
            grid = _grid(np.array([-r, -r, -length / 2]), np.array([r, r, length / 2]), pitch)
            grid = grid[np.einsum("ij,ij->i", grid[:, :2], grid[:, :2]) <= r * r]
        return transform_points(self.t, grid)

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(N,) whether each link-frame point lies inside the element (closed)."""
        p = transform_points(self.inv, points)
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
