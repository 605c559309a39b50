"""The torch kernels of a `Robot`'s compiled chain (`ikml.robot.model` derives the product),
functions of the robot that its methods are bound to.

Two layouts of the same product, both held to pytorch-kinematics by the tests: small batches are
bound by per-op overhead, so they take few ops on (N, 4, 4) matrices (`frames_mat`); large batches
are bound by memory traffic, where batched 4x4 products are slow, so they run on columns laid out
(4, 3, N) (`chain_cols`: each column of the 3x4 transform a contiguous (3, N) block, the fixed
factor one GEMM), in chunks that stay in cache.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import torch
from torch import Tensor

from ikml.robot.compile import PRISMATIC

if TYPE_CHECKING:
    from ikml.robot.model import Robot

__all__ = [
    "Consts",
    "chain_cols",
    "cols_to_pose",
    "columns",
    "consts",
    "cos_sin",
    "cross",
    "frames_mat",
    "motion",
    "small_host_array",
    "to_variables",
]


class Consts(NamedTuple):
    """The compiled chain in one dtype and on one device (cached per (dtype, device)); m is the
    number of physical joints (mimic ones included), n the number of variables."""

    pre: Tensor  # (4, 4) P_0
    mc: Tensor  # (m, 4, 4) the c_i part of J_i(q_i) · P_i (Cz · P_i; P_i for prismatic)
    ms: Tensor  # (m, 4, 4) the s_i part (Sz · P_i; Dz · P_i for prismatic)
    m0: Tensor  # (m, 4, 4) the constant part (Ez · P_i; 0 for prismatic)
    post_t: Tensor  # (m, 4, 4) P_i^T, for the column layout
    pre_cols: Tensor  # (4, 3, 1) the columns of P_0's top rows
    sign: Tensor  # (2, 1, 1) [1, -1]: the column layout's xy rotation
    limits: Tensor  # (n, 2) [rad | m]
    mult: Tensor  # (m,) mimic multipliers (1 for a variable's own joint)
    off: Tensor  # (m,) mimic offsets [rad | m] (0 for a variable's own joint)


def consts(robot: Robot, dtype: torch.dtype, device: torch.device) -> Consts:
    """The compiled chain in ``dtype`` on ``device``, cached on the robot."""
    key = (dtype, device)
    hit = robot._cache.get(key)
    if hit is None:
        pre, mc, ms, m0 = (
            t.to(device=device, dtype=dtype) for t in (robot._pre, robot._mc, robot._ms, robot._m0)
        )
        pre_cols = pre[:3].T.reshape(4, 3, 1).contiguous()  # (4, 3, 1) columns of P_0
        sign = torch.tensor([1.0, -1.0], dtype=dtype, device=device)[:, None, None]
        limits = robot.limits_in(dtype, device)
        p_i = torch.where(robot._slides_t.to(device)[:, None, None], mc, mc + m0)
        post_t = p_i.transpose(1, 2).contiguous()  # (m, 4, 4) P_i^T
        mult = torch.as_tensor(robot._mult, dtype=dtype, device=device)
        off = torch.as_tensor(robot._off, dtype=dtype, device=device)
        hit = Consts(pre, mc, ms, m0, post_t, pre_cols, sign, limits, mult, off)
        robot._cache[key] = hit
    return hit


def motion(robot: Robot, q: Tensor, k: Consts) -> tuple[Tensor, Tensor]:
    """Variables q (..., n) -> the factors' (c, s) pairs (..., m) of the physical joints:
    (cos, sin) of revolute joints, (1, value) of prismatic ones; mimic joints follow."""
    if not robot._identity:
        q = q[..., robot._src_t.to(q.device)] * k.mult + k.off
    c, s = cos_sin(q)
    if robot.is_prismatic.any():
        pris = robot._slides_t.to(q.device)
        c = torch.where(pris, torch.ones_like(c), c)
        s = torch.where(pris, q, s)
    return c, s


def to_variables(robot: Robot, jac: Tensor, dim: int) -> Tensor:
    """Jacobian columns of the m physical joints (along ``dim``) -> of the n variables: a
    mimic joint's column, times its multiplier, adds into its source's."""
    if robot._identity:
        return jac
    shape = [1] * jac.ndim
    shape[dim] = -1
    mult = torch.as_tensor(robot._mult, dtype=jac.dtype, device=jac.device).reshape(shape)
    out_shape = list(jac.shape)
    out_shape[dim] = robot.dof
    out = torch.zeros(out_shape, dtype=jac.dtype, device=jac.device)
    return out.index_add(dim, robot._src_t.to(jac.device), jac * mult)


def columns(robot: Robot, z: Tensor, p: Tensor, p_ee: Tensor, dim: int, joint_dim: int) -> Tensor:
    """Geometric-Jacobian columns (stacked along ``dim``) from the joint axes z, origins p and
    the flange position p_ee (3-vectors along ``dim``, joints along ``joint_dim``):
    [z x (p_ee - p); z] revolute, [z; 0] prismatic."""
    v = cross(z, p_ee - p, dim=dim)
    w = z
    if robot.is_prismatic.any():
        shape = [1] * z.ndim
        shape[joint_dim] = -1
        pris = robot._slides_t.to(z.device).reshape(shape)
        v = torch.where(pris, z, v)
        w = torch.where(pris, torch.zeros_like(z), z)
    return torch.cat([v, w], dim=dim)


def frames_mat(robot: Robot, q: Tensor) -> list[Tensor]:
    """q (N, n) -> m + 1 transforms (N, 4, 4): frame k is the pose just before physical
    joint k+1's motion (its z column is that joint's axis); frame m is the flange."""
    k = consts(robot, q.dtype, q.device)
    pre, mc, ms, m0 = k.pre, k.mc, k.ms, k.m0
    c, s = motion(robot, q, k)
    c, s = c[..., None, None], s[..., None, None]
    a = (c * mc + s * ms + m0).unbind(1)  # m x (N, 4, 4): J_i(q_i) · P_i
    t = pre.expand(q.shape[0], 4, 4)
    frames = [t]
    for a_i in a:
        t = torch.bmm(t, a_i)  # bmm skips matmul's broadcasting logic: tiny batches
        frames.append(t)
    return frames


def chain_cols(robot: Robot, qt: Tensor, keep_frames: bool) -> tuple[Tensor, list[Tensor]]:
    """qt (n, N) -> flange columns (4, 3, N), and the pre-joint columns (4, 3, N) of every
    physical joint when keep_frames (column 2 = joint axis, column 3 = joint origin)."""
    n_rows = qt.shape[1]
    k = consts(robot, qt.dtype, qt.device)
    post_t, cols, sign = k.post_t, k.pre_cols, k.sign
    c, s = motion(robot, qt.T, k)
    c, s = c.T[:, None, None], s.T[:, None, None]  # (m, 1, 1, N)
    t = cols.expand(4, 3, n_rows)
    frames = []
    for i in range(len(robot._kinds)):
        if keep_frames:
            frames.append(t)
        if robot._kinds[i] == PRISMATIC:
            # columns of T · Tz(d): x, y, z unchanged, p' = p + d z
            u = torch.cat([t[:3], t[3:] + s[i] * t[2:3]])
        else:
            xy = t[:2]
            # columns of T · Rz(q): [x', y'] = c [x, y] + s [y, -x]; z and p unchanged
            u = torch.cat([c[i] * xy + s[i] * (xy.flip(0) * sign), t[2:].expand(2, 3, n_rows)])
        t = (post_t[i] @ u.reshape(4, 3 * n_rows)).reshape(4, 3, n_rows)
    return t, frames


def cols_to_pose(t: Tensor) -> Tensor:
    """(4, 3, N) columns -> (N, 4, 4) homogeneous transforms."""
    top = t.permute(2, 1, 0)  # (N, 3, 4)
    bottom = torch.zeros_like(top[:, :1])
    bottom[..., 3] = 1.0
    return torch.cat([top, bottom], dim=1)


def small_host_array(t: Tensor, max_numel: int = 65536) -> np.ndarray | None:
    """A numpy view of a small float CPU tensor off the autograd graph, else None.

    Small-batch bookkeeping (limit checks, clamps) costs a few numpy calls instead of torch ops,
    whose fixed cost of microseconds each dominates a one-target solve.
    """
    if (
        t.device.type == "cpu"
        and t.dtype in (torch.float64, torch.float32)
        and not t.requires_grad
        and t.numel() <= max_numel
    ):
        return t.numpy()
    return None


def cross(a: Tensor, b: Tensor, dim: int) -> Tensor:
    """Cross product along ``dim`` (size 3) by slicing: cheaper than linalg.cross on strided
    batch-last layouts."""
    a0, a1, a2 = a.unbind(dim)
    b0, b1, b2 = b.unbind(dim)
    return torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], dim=dim)


def cos_sin(x: Tensor) -> tuple[Tensor, Tensor]:
    """cos and sin of joint angles x. Float64 on the CPU off the autograd graph goes through
    numpy's libm: torch's multi-threaded float64 cos was seen off by up to 1e-8 in some
    processes (about one in fifteen, depending on how its threads started), where FK must hold
    pytorch-kinematics to 1e-12 m."""
    if x.dtype == torch.float64 and x.device.type == "cpu" and not x.requires_grad:
        a = x.numpy()
        return torch.from_numpy(np.cos(a)), torch.from_numpy(np.sin(a))
    return torch.cos(x), torch.sin(x)
