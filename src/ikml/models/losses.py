"""The FFNN's training losses (``model.loss``), on the standardised network output z.

- ``mse``: joint-space mean squared error of the standardised joint vector, the paper's choice.
  For a redundant arm one position has a continuum of joint solutions, so the MSE optimum is their
  mean, which is generally not a solution at all.
- ``fk``: the flange position error of FK(predicted q) [m], by `ikml.scoring.pose_errors` (its torch
  path: differentiable, in the network's float32), plus a penalty for leaving the joint limits.
  Any one solution is optimal, so the net is free to pick a consistent branch instead of
  averaging branches. A pose net (``inputs="pose"``) adds ``rot_weight`` times the geodesic
  rotation error [rad] of FK(predicted q) against the target orientation (`geodesic_rad`).
- ``refined``: the pose error *after* ``refine_steps`` unrolled LM steps from the prediction
  (`ikml.lsq.unrolled_lm`, on the autograd graph), so the net only has to land in a basin of
  attraction of the refiner, not on a solution. With ``hypotheses = M > 1`` heads, the loss is
  the minimum over the heads (winner takes all), so the heads spread over the arm's branches;
  ``mean_weight`` x the mean over all heads keeps every head trained. Plus ``seed_weight`` x the
  winning seed's own error and the limit penalty of every head.

Each loss is ``loss(host, z_pred, q_true, x) -> scalar``: ``host`` is what a loss reads of the
module that trains (`LossHost`; `ikml.models.training.FFNNModule` is one), z_pred (B, M n) the
net's output, q_true (B, n) [rad], ``x`` (B, D) the input features (positions, or pose features
that `ikml.models.base.pose_from_features` turns back into the target poses).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import torch
from torch import Tensor

from ikml.lsq import unrolled_lm
from ikml.models.base import pose_from_features
from ikml.robot import Robot
from ikml.scoring import pose_errors

__all__ = [
    "LOSSES",
    "LossHost",
    "fk_loss",
    "geodesic_rad",
    "limit_penalty",
    "mse_loss",
    "pose_error_m",
    "refined_loss",
]

_NORM_EPS_M2 = 1e-14  # (0.1 µm)^2: the position error's square root stays differentiable at 0


class LossHost(Protocol):
    """What a loss reads of the module that trains (`ikml.models.training.FFNNModule`)."""

    robot: Robot | None
    inputs: str  # "position" or "pose"
    rot_weight: float  # the loss's current metres per radian (warm-up included)
    limits: Tensor  # (n, 2) [rad]
    hparams: Any  # limit_weight, hypotheses, refine_steps, seed_weight, mean_weight, ...

    def encode_q(self, q: Tensor) -> Tensor: ...

    def decode_q(self, z: Tensor) -> Tensor: ...

    def heads(self, z: Tensor) -> Tensor: ...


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


def pose_error_m(robot: Robot, q: Tensor, targets: Tensor, rot_weight: float) -> Tensor:
    """The training error of q (N, n) [rad] at targets (N, 3) [m] or (N, 4, 4): the position
    error [m] (+ ``rot_weight`` x `geodesic_rad` for poses), (N,), with finite gradients at 0."""
    if targets.ndim == 2:
        d = robot.fk_unchecked(q) - targets
        return torch.sqrt((d * d).sum(dim=-1) + _NORM_EPS_M2)
    pose = robot.fk_pose_unchecked(q)
    d = pose[:, :3, 3] - targets[:, :3, 3]
    err_m = torch.sqrt((d * d).sum(dim=-1) + _NORM_EPS_M2)
    return err_m + rot_weight * geodesic_rad(pose[:, :3, :3], targets[:, :3, :3])


def _robot(host: LossHost, loss: str) -> Robot:
    if host.robot is None:
        raise ValueError(f"model.loss={loss} needs the robot; pass robot= to FFNNModule")
    return host.robot


def mse_loss(host: LossHost, z_pred: Tensor, q_true: Tensor, x: Tensor) -> Tensor:
    """Joint-space MSE in standardised units (the paper's loss)."""
    return torch.mean((z_pred - host.encode_q(q_true)) ** 2)


def fk_loss(host: LossHost, z_pred: Tensor, q_true: Tensor, x: Tensor) -> Tensor:
    """Mean flange position error of FK(q_pred) [m] (pose nets: + rot_weight x the mean
    geodesic rotation error [rad]) + limit_weight x limit excursion [rad^2]."""
    robot = _robot(host, "fk")
    q_pred = host.decode_q(z_pred)
    penalty = host.hparams.limit_weight * limit_penalty(q_pred, host.limits)
    if host.inputs == "position":
        return pose_errors(robot, q_pred, x)[0].mean() + penalty
    target = pose_from_features(x)
    pose = robot.fk_pose_unchecked(q_pred)
    err_m = torch.linalg.norm(pose[:, :3, 3] - target[:, :3, 3], dim=-1)
    rot_rad = geodesic_rad(pose[:, :3, :3], target[:, :3, :3])
    return err_m.mean() + host.rot_weight * rot_rad.mean() + penalty


def refined_errors(host: LossHost, z_pred: Tensor, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(seed error (B, M), error after K LM steps (B, M), seeds (B, M, n) [rad]) of every head,
    errors by `pose_error_m` at the loss's current rotation weight. The seeds are clamped into
    the limits before the steps, as a predictor solver hands them to its refiner; the LM
    residual weighs rotation by the full ``rot_weight`` (the refiner's, not the warm-up's)."""
    robot = _robot(host, "refined")
    hp = host.hparams
    q_seed = host.heads(z_pred)  # (B, M, n)
    b, m, n = q_seed.shape
    targets = x if host.inputs == "position" else pose_from_features(x)
    rep = targets.repeat_interleave(m, dim=0) if m > 1 else targets
    lim = host.limits
    q0 = torch.maximum(torch.minimum(q_seed, lim[:, 1]), lim[:, 0]).reshape(b * m, n)
    q_k = unrolled_lm(robot, q0, rep, hp.refine_steps, hp.refine_k, hp.refine_lambda_min,
                      float(hp.rot_weight))  # fmt: skip
    w = host.rot_weight
    err_0 = pose_error_m(robot, q0, rep, w).reshape(b, m)
    err_k = pose_error_m(robot, q_k, rep, w).reshape(b, m)
    return err_0, err_k, q_seed


def refined_loss(host: LossHost, z_pred: Tensor, q_true: Tensor, x: Tensor) -> Tensor:
    """Mean over targets of the winning head's error after K LM steps [m] (+ mean_weight x the
    mean over all heads, + seed_weight x the winner's seed error) + limit_weight x the limit
    excursion of every head [rad^2]."""
    hp = host.hparams
    err_0, err_k, q_seed = refined_errors(host, z_pred, x)
    win = err_k.detach().argmin(dim=1, keepdim=True)  # (B, 1)
    loss = err_k.gather(1, win).mean() + hp.seed_weight * err_0.gather(1, win).mean()
    if err_k.shape[1] > 1 and hp.mean_weight > 0:
        loss = loss + hp.mean_weight * err_k.mean()
    n = q_seed.shape[-1]
    return loss + hp.limit_weight * limit_penalty(q_seed.reshape(-1, n), host.limits)


LOSSES: dict[str, Callable[..., Tensor]] = {
    "mse": mse_loss,
    "fk": fk_loss,
    "refined": refined_loss,
}
