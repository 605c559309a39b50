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

The elements are `ikml.collision.geometry`'s, their solids and samples `ikml.collision.solids`',
the minimal balls `ikml.collision.minball`'s.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

# Geometry, link_geometries and resolve_mesh live in ikml.collision.geometry; re-exported here,
# where they were first published
from ikml.collision.geometry import Geometry, link_geometries, load_mesh, resolve_mesh
from ikml.collision.minball import min_ball
from ikml.collision.solids import Solid, transform_points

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

#: surface spacing = tol / this: the row sampling of a triangle leaves no point farther than
#: sqrt(1 + 1/4) = 1.118 spacings from a sample
_SURFACE_FACTOR = 1.15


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
            cj, rj = min_ball(need)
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
    balls = [min_ball(work[lab == j]) for j in range(k) if np.any(lab == j)]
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
    solids = [Solid(g, load_mesh(g) if g.kind == "mesh" else None) for g in geoms]
    exact_c, exact_r = [np.zeros((0, 3))], [np.zeros(0)]
    fitted = []
    for s in solids:
        if s.geom.kind in ("sphere", "capsule"):
            c, r = _exact_spheres(s, tol_m)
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


def _exact_spheres(s: Solid, tol_m: float) -> tuple[np.ndarray, np.ndarray]:
    """A sphere element as itself, a capsule as `capsule_spheres` (link frame)."""
    if s.geom.kind == "sphere":
        return s.t[None, :3, 3].copy(), np.array([s.geom.size[0]])
    r, length = s.geom.size
    a = transform_points(s.t, np.array([[0.0, 0.0, -length / 2]]))[0]
    b = transform_points(s.t, np.array([[0.0, 0.0, length / 2]]))[0]
    return capsule_spheres(a, b, r, tol_m)


def _tightness(
    solids: list[Solid], centres: np.ndarray, radii: np.ndarray, h: float,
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


def _surface_for_distance(s: Solid, h: float) -> np.ndarray:
    if s.geom.kind in ("mesh", "box", "cylinder"):
        return s.surface(h)
    if s.geom.kind == "sphere":
        c, r = _exact_spheres(s, h)
    else:  # a capsule: the union of its radius-r balls along the segment
        c, _ = _exact_spheres(s, h)
        r = np.full(len(c), s.geom.size[0])
    unit = np.random.default_rng(0).normal(size=(2000, 3))
    unit /= np.linalg.norm(unit, axis=1, keepdims=True)
    return (c[:, None, :] + r[:, None, None] * unit[None]).reshape(-1, 3)
