"""The FFNN's training losses (``model.loss``), on the standardised network output z.

- ``mse``: joint-space mean squared error of the standardised joint vector, the paper's choice.
  For a redundant arm one position has a continuum of joint solutions, so the MSE optimum is their
  mean, which is generally not a solution at all.
- ``fk``: the flange position error of FK(predicted q) [m], by `ikml.types.pose_errors` (its torch
  path: differentiable, in the network's float32), plus a penalty for leaving the joint limits.
  Any one solution is optimal, so the net is free to pick a consistent branch instead of
  averaging branches.

Each loss is ``loss(module, z_pred, q_true, pos) -> scalar`` for a
`ikml.models.training.FFNNModule`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from ikml.types import pose_errors

if TYPE_CHECKING:
    from ikml.models.training import FFNNModule

__all__ = ["LOSSES", "fk_loss", "limit_penalty", "mse_loss"]


def limit_penalty(q: Tensor, limits: Tensor) -> Tensor:
    """Mean squared excursion outside the limits [rad^2]; q (B, n), limits (n, 2)."""
    over = torch.relu(q - limits[:, 1]) + torch.relu(limits[:, 0] - q)
    return (over**2).sum(dim=-1).mean()


def mse_loss(module: FFNNModule, z_pred: Tensor, q_true: Tensor, pos: Tensor) -> Tensor:
    """Joint-space MSE in standardised units (the paper's loss)."""
    return torch.mean((z_pred - module.encode_q(q_true)) ** 2)


def fk_loss(module: FFNNModule, z_pred: Tensor, q_true: Tensor, pos: Tensor) -> Tensor:
    """Mean flange position error of FK(q_pred) [m] + limit_weight * limit excursion [rad^2]."""
    if module.robot is None:
        raise ValueError("model.loss=fk needs the robot; pass robot= to FFNNModule")
    q_pred = module.decode_q(z_pred)
    err_m = pose_errors(module.robot, q_pred, pos)[0]
    return err_m.mean() + module.hparams.limit_weight * limit_penalty(q_pred, module.limits)


LOSSES: dict[str, Callable[..., Tensor]] = {"mse": mse_loss, "fk": fk_loss}
