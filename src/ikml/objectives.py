"""What a solution is judged by beyond reaching its target: the objectives of TRAC-IK's solve
types, as values to minimise over several solutions of one target.

- ``speed``: the first solution found (no ranking: today's behaviour).
- ``closest``: the weighted squared joint distance to the current configuration ``q_current``
  (TRAC-IK's Distance): a warm start that stays on its branch.
- ``posture``: the weighted squared joint distance to a reference posture ``q_ref``.
- ``manipulability``: minus Yoshikawa's measure √det(J Jᵀ) of the full 6 x n Jacobian (TRAC-IK's
  Manip1): away from singularities.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from ikml import kernels
from ikml.robot import Robot

__all__ = ["OBJECTIVES", "manipulability", "objective_values"]

OBJECTIVES = ("speed", "closest", "posture", "manipulability")


def manipulability(robot: Robot, q: Tensor | np.ndarray) -> Tensor | np.ndarray:
    """Yoshikawa's manipulability √det(J Jᵀ) of joint vectors q (B, n) [rad] -> (B,), in q's form
    (numpy or torch), from the full 6 x n geometric Jacobian in float64."""
    host = isinstance(q, np.ndarray)
    qt = torch.from_numpy(q) if host else q.detach()
    if host:
        # small host batches: torch's intra-op threads on tiny ops stall on a busy core
        with kernels.torch_threads(kernels.threads_for(qt.shape[0])):
            jac = robot.jacobian(qt.to(torch.float64)).numpy()  # (B, 6, n)
        gram = jac @ jac.transpose(0, 2, 1)
        # clamp: a singular configuration's determinant rounds to a tiny negative number
        return np.sqrt(np.maximum(np.linalg.det(gram), 0.0))
    jac = robot.jacobian(qt.to(torch.float64))
    gram = jac @ jac.transpose(1, 2)
    return torch.linalg.det(gram).clamp_min(0.0).sqrt().to(q.device)


def objective_values(
    objective: str,
    robot: Robot,
    q: Tensor | np.ndarray,
    reference: Tensor | np.ndarray | None,
    weights: Tensor | np.ndarray | None,
) -> Tensor | np.ndarray:
    """The value to minimise of candidates q (B, S, n) [rad] -> (B, S), in q's form.

    ``reference`` (B, n) is q_current for ``closest`` and q_ref for ``posture``; ``weights``
    (n,) weigh the joints of those distances (None: all 1).
    """
    b, s, n = q.shape
    if objective == "speed":
        return q[..., 0] * 0.0
    if objective == "manipulability":
        return -manipulability(robot, q.reshape(b * s, n)).reshape(b, s)
    if objective not in ("closest", "posture"):
        raise ValueError(f"objective must be one of {list(OBJECTIVES)}, got {objective!r}")
    diff = robot.joint_delta(q, reference[:, None, :])  # continuous joints: the short way
    sq = diff * diff
    return (sq if weights is None else sq * weights).sum(-1)
