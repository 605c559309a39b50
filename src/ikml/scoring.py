"""The one error function (`pose_errors`): position and orientation error of joint vectors
against targets, in metres and radians; compiled on the CPU, torch elsewhere."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

from ikml import kernels
from ikml.inputs import target_kind
from ikml.robot import Robot

if TYPE_CHECKING:
    from ikml.problem import IKProblem

__all__ = [
    "KIND_CODES",
    "Z_AXIS",
    "check_rows_of",
    "host_scorable",
    "nearest_rotations",
    "pose_errors",
]

Z_AXIS = (0.0, 0.0, 1.0)
KIND_CODES = {"position": 0, "pose": 1, "axis": 2}  # ikml.kernels.chain.KIND_*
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


def check_rows_of(
    problem: IKProblem, q: np.ndarray
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """Errors and success (converged, inside the limits) of q (B, n) float64 numpy against the
    problem's targets, in one compiled call."""
    from ikml.kernels.chain import check_rows  # numba loads on first use

    pre, post, limits = problem.robot.kernel_chain(np.float64)
    kind = problem.kind
    t = problem.targets.detach()
    t_np = np.ascontiguousarray((t[:, :3, :].reshape(-1, 12) if kind == "pose" else t).numpy())
    axis = _AXIS_Z64 if problem.tool_axis is Z_AXIS else np.asarray(problem.tool_axis)
    threads = kernels.threads_for(q.shape[0])
    err, rot, ok = check_rows(KIND_CODES[kind], np.ascontiguousarray(q), t_np, axis, pre, post,
                              limits, problem.tol_m, problem.rot_tol_rad, threads)  # fmt: skip
    return err, None if kind == "position" else rot, ok


def _pose_errors_compiled(
    robot: Robot, q: Tensor, targets: Tensor, kind: str, tool_axis
) -> tuple[Tensor, Tensor | None]:
    from ikml.kernels.chain import score_rows  # numba loads on first use

    pre, post, _ = robot.kernel_chain(np.float64)
    q_np = np.ascontiguousarray(q.numpy())
    if kind == "pose":
        t_np = np.ascontiguousarray(targets[:, :3, :].numpy()).reshape(-1, 12)
    else:
        t_np = np.ascontiguousarray(targets.numpy())
    axis = _AXIS_Z64 if tool_axis is Z_AXIS else np.asarray(tool_axis, dtype=np.float64)
    threads = kernels.threads_for(q_np.shape[0])
    err_m, rot = score_rows(KIND_CODES[kind], q_np, t_np, axis, pre, post, threads)
    return torch.from_numpy(err_m), None if kind == "position" else torch.from_numpy(rot)


def nearest_rotations(poses: Tensor) -> Tensor | None:
    """Poses (B, 4, 4) float64 with each rotation block replaced by the nearest rotation (its
    polar factor), or None where every block is a rotation to rounding already.

    Compiled on the CPU (`ikml.kernels.chain.nearest_rotations`, the same steps); elsewhere
    Newton-Schulz steps ``R <- R (I - ½ (RᵀR - I))`` in torch, quadratic from the
    `ikml.inputs.POSE_TOL` deviations the input check lets through (1e-5 -> 1e-10 -> 1e-20).
    """
    if poses.device.type == "cpu" and not poses.requires_grad and kernels.available():
        from ikml.kernels.chain import nearest_rotations as compiled

        out = compiled(poses.detach().numpy())
        return None if out is None else torch.from_numpy(out)
    r = poses[:, :3, :3]
    eye = torch.eye(3, dtype=r.dtype, device=r.device)
    moved = False
    for _ in range(6):
        gram = r.transpose(1, 2) @ r - eye
        if float(gram.detach().abs().max()) <= 1e-13:
            break
        r = r - 0.5 * (r @ gram)
        moved = True
    if not moved:
        return None
    out = poses.clone()
    out[:, :3, :3] = r
    return out
