"""Checks of the targets a caller gives, before anything is solved: shapes, finite values,
positions in range, rigid poses. Errors are ValueErrors naming the first offending rows."""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

__all__ = ["MAX_ABS_POSITION_M", "POSE_TOL", "check_targets", "target_kind"]


# a rigid pose: rotation block R with max |RᵀR - I| <= POSE_TOL and |det R - 1| <= POSE_TOL, bottom
# row within POSE_TOL of [0 0 0 1]. 1e-5 admits float32 poses (an FK chain in float32 drifts by
# ~1e-6) and changes no orientation error by more than ~6e-4 degrees.
POSE_TOL = 1e-5
# positions are refused beyond 1000 km: far past any arm's reach, and squared errors of
# anything below it stay finite even in float32 (whose squares overflow near 1.8e19)
MAX_ABS_POSITION_M = 1e6


def check_targets(t: Tensor) -> None:
    """ValueError naming the first offending rows of (B, 3), (B, 6) or (B, 4, 4) targets."""
    b = t.shape[0]
    host = t.device.type == "cpu" and t.dtype in (torch.float32, torch.float64)
    arr = t.detach().numpy() if host else None
    few = host and b <= 8  # a one-target solve costs microseconds: plain floats for a few rows
    rows = arr.tolist() if few else None
    pos_of = (lambda x: x[:, :3, 3]) if t.ndim == 3 else (lambda x: x[:, :3])
    if few:
        flat = [v for row in rows for v in (row if t.ndim == 2 else row[0] + row[1] + row[2])]
        pos = [row[:3] for row in rows] if t.ndim == 2 else [[r[0][3], r[1][3], r[2][3]]
                                                              for r in rows]  # fmt: skip
        ok = all(math.isfinite(v) for v in flat) and all(
            abs(v) <= MAX_ABS_POSITION_M for p in pos for v in p
        )
        if t.ndim == 3:
            ok = ok and all(math.isfinite(v) for r in rows for v in r[3])
    else:
        # one numpy pass on the CPU: NaN fails the bound too
        ok = (
            host
            and bool((np.abs(pos_of(arr)) <= MAX_ABS_POSITION_M).all())
            and bool(np.isfinite(arr).all())
        )
    if not ok:
        finite = torch.isfinite(t).reshape(b, -1).all(dim=1)
        if not bool(finite.all()):
            bad = (~finite).nonzero()[:, 0].tolist()
            raise ValueError(f"targets has non-finite values in rows {bad[:10]}")
        huge = pos_of(t).abs().amax(dim=1) > MAX_ABS_POSITION_M
        if bool(huge.any()):
            bad = huge.nonzero()[:, 0].tolist()
            raise ValueError(
                f"targets has positions beyond {MAX_ABS_POSITION_M:g} m in rows {bad[:10]} "
                "(positions are in metres)"
            )
    if t.ndim == 2:
        return
    if few:
        per_row = [_rigidity_of(row) for row in rows]
        if max(max(d) for d in per_row) <= POSE_TOL:
            return
        devs = tuple(np.asarray(d) for d in zip(*per_row))
    elif host:
        # entries batch last, m[4 i + j] = T[:, i, j] (16, B)
        m = np.ascontiguousarray(arr.astype(np.float64, copy=False).reshape(b, 16).T)
        devs = _rigidity_deviations(m, np.maximum)
    else:
        m = t.detach().to(torch.float64).reshape(b, 16).T.contiguous()
        devs = tuple(d.cpu().numpy() for d in _rigidity_deviations(m, torch.maximum))
    for dev, what in zip(
        devs,
        (
            "bottom row is not [0 0 0 1] (max deviation",
            "rotation block is not orthonormal (max |RᵀR - I|",
            "rotation block is not a proper rotation (|det R - 1|",
        ),
    ):
        rows = np.flatnonzero(dev > POSE_TOL).tolist()
        if rows:
            raise ValueError(
                f"targets[{rows[0]}] is not a rigid pose: {what} = {float(dev[rows[0]]):.3g} > "
                f"{POSE_TOL:g}); bad rows {rows[:10]}"
            )


def _rigidity_of(pose: list) -> tuple[float, float, float]:
    """`_rigidity_deviations` of one 4x4 pose given as nested lists."""
    (a, b, c, _), (d, e, f, _), (g, h, i, _), bottom = pose
    dots = (
        a * a + d * d + g * g - 1.0,
        b * b + e * e + h * h - 1.0,
        c * c + f * f + i * i - 1.0,
        a * b + d * e + g * h,
        a * c + d * f + g * i,
        b * c + e * f + h * i,
    )
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    worst_bottom = max(abs(bottom[0]), abs(bottom[1]), abs(bottom[2]), abs(bottom[3] - 1.0))
    return worst_bottom, max(abs(x) for x in dots), abs(det - 1.0)


def _rigidity_deviations(m, maximum) -> tuple:
    """From the 16 entries of B poses batch last (numpy or torch, (16, B)): the worst deviation
    of the bottom row from [0 0 0 1], of RᵀR from I and of det R from 1, each (B,)."""
    c0, c1, c2 = (m[0], m[4], m[8]), (m[1], m[5], m[9]), (m[2], m[6], m[10])

    def dot(u, v):
        return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]

    def worst(*values):
        out = abs(values[0])
        for v in values[1:]:
            out = maximum(out, abs(v))
        return out

    cross = (
        c1[1] * c2[2] - c1[2] * c2[1],
        c1[2] * c2[0] - c1[0] * c2[2],
        c1[0] * c2[1] - c1[1] * c2[0],
    )
    bottom = worst(m[12], m[13], m[14], m[15] - 1.0)
    ortho = worst(
        dot(c0, c0) - 1.0,
        dot(c1, c1) - 1.0,
        dot(c2, c2) - 1.0,
        dot(c0, c1),
        dot(c0, c2),
        dot(c1, c2),
    )
    return bottom, ortho, abs(dot(c0, cross) - 1.0)


def target_kind(targets: Tensor) -> str:
    """``"position"`` (B, 3), ``"pose"`` (B, 4, 4) or ``"axis"`` (B, 6), by shape."""
    if targets.ndim == 3:
        return "pose"
    return "axis" if targets.shape[-1] == 6 else "position"
