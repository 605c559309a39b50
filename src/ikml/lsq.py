"""Damped least squares on the pose residual, in torch, batch last: the residual and its
Jacobian rows (position, full pose, position + tool axis), the damped step, the SPD solve.

One definition for everything that takes Newton steps on tensors: the torch backend of the
refiners (`ikml.solvers.newton`), and training through unrolled refinement steps. The compiled
kernel (`ikml.kernels.chain`) is the same algorithm in numba; the tests hold the two together.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["columns", "cross_cols", "damped_step", "norm0", "residual", "spd_solve", "unrolled_lm"]

_SMALL_N = 512  # rows below which per-op overhead, not memory traffic, bounds an iteration


def spd_solve(a: Tensor, b: Tensor) -> Tensor:
    """Solve a x = b for symmetric positive definite a, batch last.

    Args:
        a: (m, m, N); b: (m, N).

    Returns:
        x (m, N). For m = 3 (the position problem) the adjugate formula is a dozen elementwise ops,
        far cheaper than N tiny LAPACK calls on a CPU; other sizes go to a batched Cholesky.
    """
    if a.shape[0] != 3:
        chol = torch.linalg.cholesky(a.permute(2, 0, 1))
        return torch.cholesky_solve(b.T[..., None], chol)[..., 0].T
    a00, a01, a02, a11, a12, a22 = a[0, 0], a[0, 1], a[0, 2], a[1, 1], a[1, 2], a[2, 2]
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    inv_det = 1.0 / (a00 * c00 + a01 * c01 + a02 * c02)
    b0, b1, b2 = b[0], b[1], b[2]
    return (
        torch.stack(
            [
                c00 * b0 + c01 * b1 + c02 * b2,
                c01 * b0 + c11 * b1 + c12 * b2,
                c02 * b0 + c12 * b1 + c22 * b2,
            ]
        )
        * inv_det
    )


def damped_step(jac: Tensor, e: Tensor, lam: Tensor) -> Tensor:
    """dq = Jᵀ (J Jᵀ + λ I)⁻¹ e, batch last. jac (m, k, N), e (m, N), lam (N,) -> dq (k, N).

    A floor of 16 ε · trace(J Jᵀ) is added to λ: it keeps J Jᵀ + λI positive definite in the
    working precision (float32 included) at singular configurations.
    """
    floor = 16 * torch.finfo(jac.dtype).eps
    if jac.shape[-1] <= _SMALL_N or jac.shape[0] != 3:
        # few rows: bound by per-op overhead, where batched LAPACK on (N, m, m) takes fewer ops
        jb = jac.permute(2, 0, 1)  # (N, m, k)
        a = jb @ jb.transpose(1, 2)  # (N, m, m)
        diag = a.diagonal(dim1=1, dim2=2)
        diag.add_((lam + floor * diag.sum(dim=-1))[:, None])
        y = torch.cholesky_solve(e.T[..., None], torch.linalg.cholesky_ex(a)[0])
        return (jb.transpose(1, 2) @ y)[..., 0].T
    jjt = (jac[:, None] * jac[None]).sum(dim=2)  # (m, m, N)
    diag = jjt.diagonal(dim1=0, dim2=1)  # (N, m) view
    diag.add_((lam + floor * diag.sum(dim=-1))[:, None])
    return (jac * spd_solve(jjt, e)[:, None]).sum(dim=0)


def residual(
    flange: Tensor, jac: Tensor, targets: Tensor, rot_weight: float, tool_axis: Tensor
) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
    """Residual and its Jacobian rows at the current flange poses, batch last.

    Args:
        flange: (4, 3, N) pose columns x, y, z, p of the current flange poses.
        jac: (6, n, N) geometric Jacobian [v; ω].
        targets: (3, N) positions [m], (4, 3, N) pose columns, or (6, N) position + direction.
        rot_weight: metres of residual per radian of orientation error; it weighs the
            orientation rows of the residual and of the Jacobian alike (Gauss-Newton on the
            weighted residual).
        tool_axis: (3,) the flange axis that axis targets direct.

    Returns:
        e (m, N) residual [m], J (m, n, N) its Jacobian, err_m (N,) position error,
        rot_err_rad (N,) or None (position targets).
    """
    p = flange[3]
    if targets.ndim == 3:  # pose
        e_pos = targets[3] - p
        r, rt = flange[:3], targets[:3]  # (3 columns, 3, N)
        # Siciliano's orientation error ½ Σ n × n_d: the rotation vector to first order,
        # smooth everywhere, so the same Newton step serves rotation and position
        gap = cross_cols(r, rt).sum(dim=0)  # (3, N), norm 2 sin θ
        e_rot = 0.5 * gap
        tr = (r * rt).sum(dim=(0, 1))  # 1 + 2 cos θ
        # atan2, not acos((tr - 1) / 2): accurate near 0, where acos reports 0 below ~1e-8 rad
        # and has a floor near 1e-4 rad on targets rigid only to float32 precision; tiny keeps
        # the gradient finite at a zero gap
        sin2 = (gap * gap).sum(dim=0) + torch.finfo(gap.dtype).tiny
        rot_err = torch.atan2(sin2.sqrt(), tr - 1.0)
        e = torch.cat([e_pos, rot_weight * e_rot])
        j = torch.cat([jac[:3], rot_weight * jac[3:]])
        return e, j, norm0(e_pos), rot_err
    e_pos = targets[:3] - p
    if targets.shape[0] == 3:
        return e_pos, jac[:3], norm0(e_pos), None
    # position + axis: the rotation that takes the flange axis a onto the target direction b is
    # angle(a, b) about a x b; only its two components across a can be controlled
    axis = tool_axis.to(flange.dtype)
    a = (flange[:3] * axis[:, None, None]).sum(dim=0)  # (3, N)
    b = targets[3:]
    c = cross_cols(a[None], b[None])[0]
    sin_ab = norm0(c)
    rot_err = torch.atan2(sin_ab, (a * b).sum(dim=0))
    b2 = (b * b).sum(dim=0)
    # a zero direction (one that bypassed IKProblem) has every angle 0: none meets it
    rot_err = torch.where((b2 > 0) & (b2 < math.inf), rot_err, math.inf)
    helper = torch.zeros_like(a)
    use_x = a[0].abs() < 0.9
    helper[0] = use_x.to(a.dtype)
    helper[1] = (~use_x).to(a.dtype)
    u = cross_cols(helper[None], a[None])[0]
    u = u / norm0(u)
    v = cross_cols(a[None], u[None])[0]
    f = torch.where(sin_ab > 1e-12, rot_err / sin_ab.clamp_min(1e-12), torch.zeros_like(sin_ab))
    e_u = torch.where(
        (sin_ab <= 1e-12) & (rot_err > 1.0), torch.full_like(f, math.pi), f * (u * c).sum(0)
    )
    e_v = f * (v * c).sum(0)
    z = jac[3:]  # (3, n, N)
    j_axis = torch.stack([(u[:, None] * z).sum(0), (v[:, None] * z).sum(0)])
    e = torch.cat([e_pos, rot_weight * torch.stack([e_u, e_v])])
    return e, torch.cat([jac[:3], rot_weight * j_axis]), norm0(e_pos), rot_err


def norm0(x: Tensor) -> Tensor:
    """Euclidean norm over dim 0; linalg.norm's strided reduction is far slower here."""
    return (x * x).sum(dim=0).sqrt()


def cross_cols(a: Tensor, b: Tensor) -> Tensor:
    """Cross product along dim 1 of (c, 3, N) tensors."""
    a0, a1, a2 = a.unbind(1)
    b0, b1, b2 = b.unbind(1)
    return torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], dim=1)


def columns(targets: Tensor) -> Tensor:
    """Targets (N, ...) in the torch loop's batch-last layout: (3, N), (4, 3, N) pose columns
    or (6, N)."""
    return (targets.T if targets.ndim == 2 else targets[:, :3, :].permute(2, 1, 0)).contiguous()


def unrolled_lm(
    robot,
    q0: Tensor,
    targets: Tensor,
    steps: int,
    k: float = 0.1,
    lambda_min: float = 1e-9,
    rot_weight: float = 0.5,
    tool_axis: Tensor | tuple[float, float, float] | None = None,
) -> Tensor:
    """``steps`` Levenberg-Marquardt steps from q0 on the autograd graph, nothing else.

    The step of `ikml.solvers.newton.LevenbergMarquardt` (its torch backend): ``dq = Jᵀ (J Jᵀ
    + λ I)⁻¹ e``, ``λ = lambda_min + k · ½‖e‖²``, on the `residual` of the target kind, the
    result wrapped into the joint limits (`ikml.robot.Robot.wrap`) after every step. Unlike
    the refiner it checks no convergence, keeps no best-so-far and restarts nothing, so the
    map q0 -> q_K is smooth enough to train through (refinement-aware seeds).

    Args:
        robot: the arm (`ikml.robot.Robot`).
        q0: (N, n) seeds [rad]; their dtype is the loop's (float32 for training is fine:
            `damped_step` keeps its floor in the working precision).
        targets: (N, 3) positions [m], (N, 4, 4) poses or (N, 6) position + direction.
        steps: K >= 0 (0 returns q0).
        k, lambda_min: the damping (`conf/solver/lm.yaml`'s defaults).
        rot_weight: residual metres per radian (pose and axis targets).
        tool_axis: (3,) the flange axis that axis targets direct (default z).

    Returns:
        q_K (N, n) [rad], in q0's dtype and device.
    """
    if int(steps) < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    if q0.ndim != 2 or q0.shape[0] != targets.shape[0]:
        raise ValueError(
            f"q0 must be (N, n) beside targets (N, ...), got {tuple(q0.shape)} and "
            f"{tuple(targets.shape)}"
        )
    axis = torch.as_tensor((0.0, 0.0, 1.0) if tool_axis is None else tool_axis)
    axis = axis.to(dtype=q0.dtype, device=q0.device)
    tgt = columns(targets.to(q0.dtype))
    qt = q0.T
    for _ in range(int(steps)):
        flange, jac6 = robot.fk_jacobian_cols(qt.contiguous())
        e, jac, _, _ = residual(flange, jac6, tgt, rot_weight, axis)
        lam = lambda_min + k * 0.5 * (e * e).sum(dim=0)
        qt = robot.wrap(qt + damped_step(jac, e, lam), dim=0)
    return qt.T
