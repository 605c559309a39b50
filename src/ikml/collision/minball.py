"""Minimal enclosing balls of point sets (`min_ball`): move-to-front Welzl on an active set
grown by the farthest violators, the radius the exact largest distance from the centre.
numpy float64.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["min_ball"]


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


def min_ball(points: np.ndarray) -> tuple[np.ndarray, float]:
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
