"""Constant rigid transforms in float64 numpy, for building and compiling chains (not hot loops)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = ["axis_to_z_frame", "homogeneous", "rot_axis", "rot_x", "rot_y", "rot_z"]


def rot_x(a: float) -> np.ndarray:
    """(3, 3) rotation about x by ``a`` [rad]."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)


def rot_y(a: float) -> np.ndarray:
    """(3, 3) rotation about y by ``a`` [rad]."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=np.float64)


def rot_z(a: float) -> np.ndarray:
    """(3, 3) rotation about z by ``a`` [rad]."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)


def rot_axis(axis: Sequence[float] | np.ndarray, a: float) -> np.ndarray:
    """(3, 3) rotation about the unit vector ``axis`` by ``a`` [rad] (Rodrigues)."""
    k = np.asarray(axis, dtype=np.float64)
    cross = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(a) * cross + (1.0 - math.cos(a)) * (cross @ cross)


def homogeneous(rot: np.ndarray | None = None, pos: Sequence[float] | None = None) -> np.ndarray:
    """(4, 4) transform from a rotation (3, 3) and a translation (3,) [m] (identity parts when
    omitted)."""
    m = np.eye(4, dtype=np.float64)
    if rot is not None:
        m[:3, :3] = rot
    if pos is not None:
        m[:3, 3] = np.asarray(pos, dtype=np.float64)
    return m


def axis_to_z_frame(axis: np.ndarray) -> np.ndarray:
    """A rotation A (3, 3) with A @ e_z = axis, so that Rot(axis, q) = A · Rz(q) · A^T."""
    z = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)
