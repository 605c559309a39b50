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
    "host_scorable",
    "host_targets",
    "pose_errors",
    "score_host",
    "tensor_targets",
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


def score_host(
    problem: IKProblem, q: np.ndarray, targets: np.ndarray
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """err_m (N,), rot_rad (N,) or None, success (N,) (converged and within the limits) of
    q (N, n) [rad] against targets (N, 3) / (N, 12) / (N, 6) in `host_targets`' layout, float64,
    in one compiled call (torch where numba is missing)."""
    kind = problem.kind
    q = np.ascontiguousarray(q, dtype=np.float64)
    if not kernels.available():
        robot = problem.robot
        qt = torch.from_numpy(q)
        err, rot = pose_errors(robot, qt, tensor_targets(targets, kind), problem.tool_axis)
        ok = problem.converged(err, rot) & robot.within_limits(qt)
        free = problem.collision_free(qt)
        ok = ok if free is None else ok & free
        return err.numpy(), None if rot is None else rot.numpy(), ok.numpy()
    from ikml.kernels.chain import check_rows  # numba loads on first use

    pre, post, limits = problem.robot.kernel_chain(np.float64)
    axis = problem.axis_array()
    threads = kernels.threads_for(q.shape[0])
    err, rot, ok = check_rows(KIND_CODES[kind], q, targets, axis, pre, post, limits,
                              problem.tol_m, problem.rot_tol_rad, threads)  # fmt: skip
    free = problem.collision_free(q)
    return err, None if kind == "position" else rot, ok if free is None else ok & free


def host_targets(targets: Tensor) -> np.ndarray:
    """Targets (B, 3) / (B, 4, 4) / (B, 6) as the compiled kernels take them: float64 numpy
    (B, 3), (B, 12) (a pose's top rows [R | p] flattened) or (B, 6), C-contiguous."""
    t = targets.detach()
    if t.ndim == 3:
        t = t[:, :3, :].reshape(t.shape[0], 12)
    if t.device.type != "cpu" or t.dtype != torch.float64:
        t = t.to("cpu", torch.float64)
    return np.ascontiguousarray(t.numpy())


def tensor_targets(rows: np.ndarray, kind: str) -> Tensor:
    """The inverse of `host_targets`: rows (B, 3) / (B, 12) / (B, 6) -> a float64 CPU tensor of
    the kind's shape ((B, 4, 4) for poses)."""
    t = torch.from_numpy(rows)
    if kind != "pose":
        return t
    bottom = t.new_tensor([0.0, 0.0, 0.0, 1.0]).expand(t.shape[0], 1, 4)
    return torch.cat([t.reshape(-1, 3, 4), bottom], dim=1)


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
