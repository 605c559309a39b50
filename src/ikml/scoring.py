"""The one error function (`pose_errors`): position and orientation error of joint vectors
against targets, in metres and radians; compiled on the CPU, torch elsewhere."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from ikml import kernels
from ikml.inputs import target_kind
from ikml.robot import Robot
from ikml.rows import KIND_CODES, host_targets, pose_rows, tensor_targets

__all__ = [
    "KIND_CODES",
    "Z_AXIS",
    "host_scorable",
    "host_targets",
    "pose_errors",
    "score_host",
    "tensor_targets",
]

Z_AXIS = (0.0, 0.0, 1.0)
_AXIS_Z64 = np.array(Z_AXIS)


def pose_errors(
    robot: Robot,
    q: Tensor,
    targets: Tensor,
    tool_axis: Sequence[float] | Tensor = Z_AXIS,
) -> tuple[Tensor, Tensor | None]:
    """Position and orientation error of joint vectors against targets.

    Float64 CPU tensors off the autograd graph go through the compiled FK (one call instead of
    ~30 torch ops); everything else through torch.

    Args:
        robot: the arm.
        q: (N, n) [rad] joint vectors.
        targets: (N, 3) positions [m], (N, 4, 4) poses, or (N, 6) positions + unit tool-axis
            directions (see `IKProblem`).
        tool_axis: (3,) the flange axis that axis targets direct (default z).

    Returns:
        err_m (N,) Euclidean position error [m]; rot_err_rad (N,) the geodesic rotation error
        (poses) or the angle between the tool axis and its target direction (axis targets; inf
        for a zero direction) [rad], None for position targets. The angle is atan2 of the
        rotation's sine and cosine terms, accurate near 0 (acos of the trace is not).
    """
    kind = target_kind(targets)
    if host_scorable(q, targets):
        return _pose_errors_compiled(robot, q, targets, kind, tool_axis)
    if kind == "position":
        return torch.linalg.norm(robot.fk_unchecked(q) - targets, dim=-1), None
    pose = robot.fk_pose_unchecked(q)
    pos = targets[:, :3] if kind == "axis" else targets[:, :3, 3]
    err_m = torch.linalg.norm(pose[:, :3, 3] - pos, dim=-1)
    if kind == "axis":
        axis = torch.as_tensor(tool_axis, dtype=pose.dtype, device=pose.device)
        a = pose[:, :3, :3] @ axis  # (N, 3)
        b = targets[:, 3:]
        cross = torch.linalg.cross(a, b, dim=-1).norm(dim=-1)
        angle = torch.atan2(cross, (a * b).sum(dim=-1))
        # a zero direction (one that bypassed IKProblem) would make every angle 0: none meets it
        n2 = (b * b).sum(dim=-1)
        return err_m, torch.where((n2 > 0) & (n2 < math.inf), angle, math.inf)
    r, rt = pose[:, :3, :3], targets[:, :3, :3]
    # Σ_c R[:, c] x R_t[:, c] has norm 2 sin θ, tr(R_tᵀ R) - 1 is 2 cos θ: atan2 of the two is
    # accurate at every angle, where acos((tr - 1) / 2) reports 0 below ~1e-8 rad and has a floor
    # near 1e-4 rad on rotations rigid only to float32 precision
    gap = torch.linalg.cross(r, rt, dim=1).sum(dim=2)  # (N, 3)
    tr = (r * rt).sum(dim=(-2, -1))
    # tiny keeps the gradient finite at a zero gap (sqrt's slope is infinite at 0)
    sin2 = (gap * gap).sum(dim=-1) + torch.finfo(gap.dtype).tiny
    return err_m, torch.atan2(sin2.sqrt(), tr - 1.0)


def host_scorable(q: Tensor, targets: Tensor) -> bool:
    """Float64 CPU tensors off the autograd graph, with the compiled FK at hand."""
    return (
        q.dtype == torch.float64
        and targets.dtype == torch.float64
        and q.device.type == "cpu"
        and targets.device.type == "cpu"
        and not (q.requires_grad or targets.requires_grad)
        and kernels.available()
    )


def score_host(
    robot: Robot,
    kind: str,
    q: np.ndarray,
    targets: np.ndarray,
    tool_axis: Sequence[float],
    tol_m: float,
    rot_tol_rad: float,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """err_m (N,), rot_rad (N,) or None, ok (N,) (converged and within the limits; collisions
    are the caller's) of q (N, n) [rad] against targets (N, 3) / (N, 12) / (N, 6) in
    `ikml.rows`' layout, float64, in one compiled call (torch where numba is missing)."""
    q = np.ascontiguousarray(q, dtype=np.float64)
    if not kernels.available():
        qt = torch.from_numpy(q)
        err, rot = pose_errors(robot, qt, tensor_targets(targets, kind), tool_axis)
        ok = (err < tol_m) & robot.within_limits(qt)
        if rot is not None:
            ok = ok & (rot < rot_tol_rad)
        return err.numpy(), None if rot is None else rot.numpy(), ok.numpy()
    from ikml.kernels.chain import check_rows  # numba loads on first use

    pre, post, limits = robot.kernel_chain(np.float64)
    axis = _AXIS_Z64 if tool_axis is Z_AXIS else np.asarray(tool_axis, dtype=np.float64)
    threads = kernels.threads_for(q.shape[0])
    err, rot, ok = check_rows(KIND_CODES[kind], q, targets, axis, pre, post, limits,
                              tol_m, rot_tol_rad, threads)  # fmt: skip
    return err, None if kind == "position" else rot, ok


def _pose_errors_compiled(
    robot: Robot, q: Tensor, targets: Tensor, kind: str, tool_axis
) -> tuple[Tensor, Tensor | None]:
    from ikml.kernels.chain import score_rows  # numba loads on first use

    pre, post, _ = robot.kernel_chain(np.float64)
    q_np = np.ascontiguousarray(q.numpy())
    t_np = pose_rows(targets.numpy()) if kind == "pose" else np.ascontiguousarray(targets.numpy())
    axis = _AXIS_Z64 if tool_axis is Z_AXIS else np.asarray(tool_axis, dtype=np.float64)
    threads = kernels.threads_for(q_np.shape[0])
    err_m, rot = score_rows(KIND_CODES[kind], q_np, t_np, axis, pre, post, threads)
    return torch.from_numpy(err_m), None if kind == "position" else torch.from_numpy(rot)
