"""The problem and result types every solver shares."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from ikml.robot import Robot

__all__ = ["MAX_ABS_POSITION_M", "POSE_TOL", "IKProblem", "IKResult", "pose_errors"]

# a rigid pose: rotation block R with max |RᵀR - I| <= POSE_TOL and |det R - 1| <= POSE_TOL, bottom
# row within POSE_TOL of [0 0 0 1]. 1e-5 admits float32 poses (an FK chain in float32 drifts by
# ~1e-6) and changes no orientation error by more than ~6e-4 degrees.
POSE_TOL = 1e-5
# positions are refused beyond 1000 km: far past any arm's reach, and squared errors of
# anything below it stay finite even in float32 (whose squares overflow near 1.8e19)
MAX_ABS_POSITION_M = 1e6


def _check_targets(t: Tensor) -> None:
    """ValueError naming the first offending rows of (B, 3) or (B, 4, 4) targets."""
    b = t.shape[0]
    finite = torch.isfinite(t).reshape(b, -1).all(dim=1)
    if not bool(finite.all()):
        bad = (~finite).nonzero()[:, 0].tolist()
        raise ValueError(f"targets has non-finite values in rows {bad[:10]}")
    pos = t if t.ndim == 2 else t[:, :3, 3]
    huge = pos.abs().amax(dim=1) > MAX_ABS_POSITION_M
    if bool(huge.any()):
        bad = huge.nonzero()[:, 0].tolist()
        raise ValueError(
            f"targets has positions beyond {MAX_ABS_POSITION_M:g} m in rows {bad[:10]} "
            "(positions are in metres)"
        )
    if t.ndim == 2:
        return
    # entries batch last, m[4 i + j] = T[:, i, j] (16, B); numpy on the CPU, where a few dozen
    # tiny torch ops would cost more than the solve of one target
    m = t.detach().to(torch.float64).reshape(b, 16).T
    if t.device.type == "cpu":
        m = np.ascontiguousarray(m.numpy())
        devs = _rigidity_deviations(m, np.maximum)
    else:
        devs = tuple(d.cpu().numpy() for d in _rigidity_deviations(m.contiguous(), torch.maximum))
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


def pose_errors(robot: Robot, q: Tensor, targets: Tensor) -> tuple[Tensor, Tensor | None]:
    """Position and orientation error of joint vectors against targets.

    Args:
        robot: the arm.
        q: (N, n) [rad] joint vectors.
        targets: (N, 3) positions [m] or (N, 4, 4) poses.

    Returns:
        err_m (N,) Euclidean position error [m]; rot_err_rad (N,) geodesic rotation error [rad],
        or None for position targets.
    """
    if targets.ndim == 2:
        return torch.linalg.norm(robot.fk_unchecked(q) - targets, dim=-1), None
    pose = robot.fk_pose_unchecked(q)
    err_m = torch.linalg.norm(pose[:, :3, 3] - targets[:, :3, 3], dim=-1)
    # trace(R_target^T R) = 1 + 2 cos(angle)
    tr = (targets[:, :3, :3] * pose[:, :3, :3]).sum(dim=(-2, -1))
    rot_err = torch.acos(((tr - 1.0) / 2.0).clamp(-1.0, 1.0))
    return err_m, rot_err


@dataclass(frozen=True)
class IKProblem:
    """B IK queries against one robot.

    Args:
        robot: the arm.
        targets: (B, 3) flange positions [m] (the paper's problem), or (B, 4, 4) flange poses:
            rigid transforms (see `POSE_TOL`); |position| <= `MAX_ABS_POSITION_M` per axis.
        tol_mm: success threshold on position error [mm] (the paper's 1 mm).
        rot_tol_deg: success threshold on orientation error [deg], full-pose targets only.
    """

    robot: Robot
    targets: Tensor
    tol_mm: float = 1.0
    rot_tol_deg: float = 1.0

    def __post_init__(self) -> None:
        t = self.targets
        if not isinstance(t, Tensor):
            raise TypeError(f"targets must be a torch.Tensor, got {type(t).__name__}")
        if not t.is_floating_point():
            raise ValueError(f"targets must be a float tensor, got dtype {t.dtype}")
        if not (t.ndim == 2 and t.shape[1] == 3) and not (t.ndim == 3 and t.shape[1:] == (4, 4)):
            raise ValueError(
                f"targets must be (B, 3) positions [m] or (B, 4, 4) poses, got {tuple(t.shape)}"
            )
        if t.shape[0] == 0:
            raise ValueError("targets is empty (B = 0)")
        _check_targets(t)
        if not (self.tol_mm > 0 and math.isfinite(self.tol_mm)):
            raise ValueError(f"tol_mm must be a positive number, got {self.tol_mm}")
        if not (self.rot_tol_deg > 0 and math.isfinite(self.rot_tol_deg)):
            raise ValueError(f"rot_tol_deg must be a positive number, got {self.rot_tol_deg}")

    @property
    def batch_size(self) -> int:
        return self.targets.shape[0]

    @property
    def full_pose(self) -> bool:
        return self.targets.ndim == 3

    @property
    def tol_m(self) -> float:
        return self.tol_mm / 1000.0

    @property
    def rot_tol_rad(self) -> float:
        return math.radians(self.rot_tol_deg)

    def converged(self, err_m: Tensor, rot_err_rad: Tensor | None) -> Tensor:
        """Whether errors (...,) meet the tolerances (limits not checked)."""
        ok = err_m < self.tol_m
        if rot_err_rad is not None:
            ok = ok & (rot_err_rad < self.rot_tol_rad)
        return ok

    def result(
        self,
        q: Tensor,
        iterations: Tensor | int = 0,
        time_s: float = 0.0,
        stage_times_s: dict[str, float] | None = None,
        history_mm: Tensor | None = None,
    ) -> IKResult:
        """Score the best joint vector per target into an `IKResult`.

        Args:
            q: (B, n) [rad], any float dtype; errors are computed in float64.
            iterations: (B,) or a scalar count.
            history_mm: (T, B) best error so far per iteration [mm], optional.
        """
        targets64 = self.targets.to(torch.float64)
        err_m, rot = pose_errors(self.robot, q.detach().to(torch.float64), targets64)
        success = self.converged(err_m, rot) & self.robot.within_limits(q.detach())
        if not isinstance(iterations, Tensor):
            iterations = torch.full((self.batch_size,), int(iterations), dtype=torch.long)
        return IKResult(
            q=q,
            err_mm=(err_m * 1000.0).to(self.targets.dtype),
            success=success,
            iterations=iterations.to(device=q.device, dtype=torch.long),
            time_s=float(time_s),
            stage_times_s=dict(stage_times_s or {}),
            history_mm=history_mm,
            rot_err_deg=None if rot is None else torch.rad2deg(rot).to(self.targets.dtype),
        )


@dataclass(frozen=True)
class IKResult:
    """The best candidate per target and how it was found.

    Attributes:
        q: (B, n) [rad] best joint vector per target.
        err_mm: (B,) position error of q [mm].
        success: (B,) bool: error below tolerance AND q within the joint limits.
        iterations: (B,) iterations used (0 for one-shot predictors; summed over stages).
        time_s: wall time of the whole solve [s].
        stage_times_s: wall time per stage of a pipeline [s].
        history_mm: (T, B) best error so far after each iteration [mm], or None.
        rot_err_deg: (B,) orientation error [deg] for full-pose targets, else None.
    """

    q: Tensor
    err_mm: Tensor
    success: Tensor
    iterations: Tensor
    time_s: float
    stage_times_s: dict[str, float] = field(default_factory=dict)
    history_mm: Tensor | None = None
    rot_err_deg: Tensor | None = None

    @property
    def success_rate(self) -> float:
        return float(self.success.double().mean())

    def __repr__(self) -> str:
        return (
            f"IKResult(B={self.q.shape[0]}, success_rate={self.success_rate:.4f}, "
            f"median_err_mm={float(self.err_mm.double().median()):.3g}, time_s={self.time_s:.4g})"
        )
