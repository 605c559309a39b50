"""The FFNN's training losses (``model.loss``), on the standardised network output z.

- ``mse``: joint-space mean squared error of the standardised joint vector, the paper's choice.
  For a redundant arm one position has a continuum of joint solutions, so the MSE optimum is their
  mean, which is generally not a solution at all.
- ``fk``: the flange position error of FK(predicted q) [m], by `ikml.scoring.pose_errors` (its torch
  path: differentiable, in the network's float32), plus a penalty for leaving the joint limits.
  Any one solution is optimal, so the net is free to pick a consistent branch instead of
  averaging branches. A pose net (``inputs="pose"``) adds ``rot_weight`` times the geodesic
  rotation error [rad] of FK(predicted q) against the target orientation (`geodesic_rad`).

Each loss is ``loss(module, z_pred, q_true, x) -> scalar`` for a
`ikml.models.training.FFNNModule`; ``x`` are the input features (positions, or pose features that
`ikml.models.base.pose_from_features` turns back into the target poses).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from ikml.models.base import pose_from_features
from ikml.scoring import pose_errors

if TYPE_CHECKING:
    from ikml.models.training import FFNNModule

__all__ = ["LOSSES", "fk_loss", "geodesic_rad", "limit_penalty", "mse_loss"]


def limit_penalty(q: Tensor, limits: Tensor) -> Tensor:
    """Mean squared excursion outside the limits [rad^2]; q (B, n), limits (n, 2)."""
    over = torch.relu(q - limits[:, 1]) + torch.relu(limits[:, 0] - q)
    return (over**2).sum(dim=-1).mean()


def geodesic_rad(r: Tensor, r_target: Tensor, eps: float = 1e-12) -> Tensor:
    """The geodesic angle between rotations r, r_target (B, 3, 3) [rad], in a form whose
    gradient stays finite at 0 and π.

    The angle `ikml.scoring.pose_errors` reports, acos((tr(R_tᵀR) - 1) / 2), has an infinite
    derivative where the error vanishes, and in float32 the cosine rounds to exactly 1 below
    ~3e-4 rad, so one well-predicted row would make a NaN gradient. Here the angle is
    atan2(sin, cos), with sin from the skew part of R_tᵀR (smoothed by ``eps``).
    """
    rel = r_target.transpose(1, 2) @ r  # (B, 3, 3)
    cos = 0.5 * (rel.diagonal(dim1=1, dim2=2).sum(dim=1) - 1.0)
    skew = torch.stack(
        [rel[:, 2, 1] - rel[:, 1, 2], rel[:, 0, 2] - rel[:, 2, 0], rel[:, 1, 0] - rel[:, 0, 1]],
        dim=1,
    )
    sin = 0.5 * torch.sqrt((skew * skew).sum(dim=1) + eps)
    return torch.atan2(sin, cos)


def mse_loss(module: FFNNModule, z_pred: Tensor, q_true: Tensor, x: Tensor) -> Tensor:
    """Joint-space MSE in standardised units (the paper's loss)."""
    return torch.mean((z_pred - module.encode_q(q_true)) ** 2)


def fk_loss(module: FFNNModule, z_pred: Tensor, q_true: Tensor, x: Tensor) -> Tensor:
    """Mean flange position error of FK(q_pred) [m] (pose nets: + rot_weight x the mean
    geodesic rotation error [rad]) + limit_weight x limit excursion [rad^2]."""
    if module.robot is None:
        raise ValueError("model.loss=fk needs the robot; pass robot= to FFNNModule")
    q_pred = module.decode_q(z_pred)
    penalty = module.hparams.limit_weight * limit_penalty(q_pred, module.limits)
    if module.inputs == "position":
        return pose_errors(module.robot, q_pred, x)[0].mean() + penalty
    target = pose_from_features(x)
    pose = module.robot.fk_pose_unchecked(q_pred)
    err_m = torch.linalg.norm(pose[:, :3, 3] - target[:, :3, 3], dim=-1)
    rot_rad = geodesic_rad(pose[:, :3, :3], target[:, :3, :3])
    return err_m.mean() + module.rot_weight * rot_rad.mean() + penalty


LOSSES: dict[str, Callable[..., Tensor]] = {"mse": mse_loss, "fk": fk_loss}
