"""Compiling a pytorch-kinematics serial chain into the factors of `ikml.robot.model`'s product
``T(q) = P_0 · J_1(q_1) · P_1 · ... · J_m(q_m) · P_m`` (every joint axis rotated onto z), and
copying a serial chain (a tool frame appended: `Robot.with_tool`).
"""

from __future__ import annotations

import copy
import itertools

import numpy as np
import pytorch_kinematics as pk
import torch
from torch import Tensor

from ikml.robot.transforms import axis_to_z_frame, homogeneous

__all__ = ["PRISMATIC", "REVOLUTE", "compile_chain", "factor_matrices", "serial_copy", "t3d"]

_F64 = torch.float64

#: joint kinds of the compiled chain (``Robot.kernel_chain``'s descriptor row)
REVOLUTE, PRISMATIC = 0, 1


def compile_chain(
    chain: pk.SerialChain,
) -> tuple[np.ndarray, list[np.ndarray], list[int], list[str]]:
    """Fold pk's frames into P_0 and [P_1..P_m] around z-axis joint motions; the kinds and
    names of the m movable joints."""
    acc = np.eye(4)
    pre: np.ndarray | None = None
    post: list[np.ndarray] = []
    kinds: list[int] = []
    names: list[str] = []
    for frame in chain._serial_frames:
        for offset in (frame.link.offset, frame.joint.offset):
            if offset is not None:
                acc = acc @ offset.get_matrix()[0].detach().cpu().numpy().astype(np.float64)
        jtype = frame.joint.joint_type
        if jtype == "fixed":
            continue
        if jtype not in ("revolute", "prismatic"):
            raise ValueError(
                f"joint {frame.joint.name!r} is {jtype}; ikml supports revolute, continuous "
                f"and prismatic joints (a planar or floating joint can be fixed with "
                f"robot.fixed_joints or left out with robot.root_link)"
            )
        a = homogeneous(axis_to_z_frame(frame.joint.axis.detach().cpu().numpy()))
        acc = acc @ a
        if pre is None:
            pre = acc
        else:
            post.append(acc)
        acc = a.T.copy()
        kinds.append(PRISMATIC if jtype == "prismatic" else REVOLUTE)
        names.append(frame.joint.name)
    if pre is None:
        raise ValueError("the chain has no movable joint")
    post.append(acc)
    return pre, post, kinds, names


def factor_matrices(post_t: Tensor, slides: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Mc, Ms, M0 (m, 4, 4) of the physical joints from P_1..P_m ``post_t`` (m, 4, 4) and
    ``slides`` (m,) bool (prismatic joints): ``J_i(q_i) · P_i = c_i · Mc_i + s_i · Ms_i + M0_i``."""
    # Rz(q) · P = cos q · (Cz P) + sin q · (Sz P) + (Ez P): linear in (cos q, sin q);
    # Tz(q) · P = 1 · P + q · (Dz P): linear in (1, q)
    cz = torch.diag(torch.tensor([1.0, 1.0, 0.0, 0.0], dtype=_F64))
    ez = torch.diag(torch.tensor([0.0, 0.0, 1.0, 1.0], dtype=_F64))
    sz = torch.zeros(4, 4, dtype=_F64)
    sz[0, 1], sz[1, 0] = -1.0, 1.0
    dz = torch.zeros(4, 4, dtype=_F64)
    dz[2, 3] = 1.0
    pris = slides[:, None, None]
    mc = torch.where(pris, post_t, cz @ post_t)
    ms = torch.where(pris, dz @ post_t, sz @ post_t)
    m0 = torch.where(pris, torch.zeros_like(post_t), ez @ post_t)
    return mc, ms, m0


def t3d(m: np.ndarray) -> pk.Transform3d:
    return pk.Transform3d(matrix=torch.as_tensor(m, dtype=_F64), dtype=_F64)


def serial_copy(chain: pk.SerialChain, frames: list[pk.Frame]) -> pk.SerialChain:
    """A new float64 serial chain through copies of ``frames`` (a serial path from the root),
    ending at the last one."""
    copies = [copy.copy(f) for f in frames]
    for parent, child in itertools.pairwise(copies):
        parent.children = [child]
    copies[-1].children = []
    return pk.SerialChain(pk.Chain(copies[0], dtype=_F64), copies[-1].name, dtype=_F64)
