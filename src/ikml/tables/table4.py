"""Table 4 / Appendix 1 metrics of a learned predictor: r² (three flavours), MSE, fitness.

- ``r2``: plain coefficient of determination, 1 - SS_res / SS_tot per joint, averaged over
  joints (scikit-learn's ``r2_score(multioutput="uniform_average")``). Can be negative.
- ``r2_abs``: the paper's quirk, ``|r2|``: the absolute value of the plain score (the paper says it
  recorded "an absolute value of r²" to account for angle wrapping). It hides a worse-than-mean
  model, so it is reported only for comparison with the paper.
- ``r2_angle``: angle-aware r², residuals and deviations wrapped to (-π, π] and deviations taken
  about the circular mean; equal to ``r2`` when no joint crosses ±π.
- ``mse_rad2``: mean squared joint error over all joints [rad²] (the paper's MSE).
- fitness: the FK position error of the predicted (clamped) joints at reachable targets [mm],
  by `ikml.scoring.pose_errors` (the one error function). Pose predictors (``inputs = pose``) meet
  the poses of the same reachable joint vectors and add the geodesic rotation error
  (``rot_fitness_deg`` mean, ``_p50``, ``_p95`` [deg]); position predictors leave those empty.
  A net with several heads (``hypotheses`` > 1) is scored on the head with the lowest FK error
  per target (`best_head`), the one its predictor solver ranks first, not on head 0 alone
  (winner-takes-all heads each cover some of the targets).

Units: errors are computed in metres and reported in millimetres (the ``*_mm`` keys), as the
columns of ``table4.csv`` (`TABLE4_COLUMNS`, written by ``ikml.train``).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ikml.robot import Robot
from ikml.scoring import pose_errors

__all__ = [
    "TABLE4_COLUMNS",
    "best_head",
    "fitness_mm",
    "fitness_targets",
    "regression_metrics",
    "wrap_to_pi",
]

#: the columns of ``outputs/table4.csv``, one row per (robot, model label)
TABLE4_COLUMNS = [
    "robot",
    "model",
    "kind",
    "inputs",
    "r2",
    "r2_abs",
    "r2_angle",
    "mse_rad2",
    "fitness_mm",
    "fitness_mm_p50",
    "fitness_mm_p95",
    "rot_fitness_deg",
    "rot_fitness_deg_p50",
    "rot_fitness_deg_p95",
    "outside_limits_rate",
    "train_time_s",
    "infer_time_s_per_1e4",
    "peak_rss_mb",
    "tree_depth",
    "epochs",
    "n_fitness_targets",
    "dataset_id",
    "checkpoint",
    "updated_utc",
]


def wrap_to_pi(a: Tensor) -> Tensor:
    """Angles (...) [rad] -> their equivalents in (-π, π]."""
    return a - 2 * math.pi * torch.ceil((a - math.pi) / (2 * math.pi))


def regression_metrics(q_pred: Tensor, q_true: Tensor) -> dict[str, float]:
    """q_pred, q_true (M, n) [rad] -> {r2, r2_abs, r2_angle, mse_rad2} (float64 arithmetic)."""
    if q_pred.shape != q_true.shape or q_pred.ndim != 2:
        raise ValueError(
            f"q_pred and q_true must both be (M, n), got {tuple(q_pred.shape)} "
            f"and {tuple(q_true.shape)}"
        )
    p, t = q_pred.to(torch.float64), q_true.to(torch.float64)
    ss_res = ((t - p) ** 2).sum(dim=0)
    ss_tot = ((t - t.mean(dim=0)) ** 2).sum(dim=0).clamp_min(1e-300)
    r2 = float((1 - ss_res / ss_tot).mean())
    circ_mean = torch.atan2(torch.sin(t).mean(dim=0), torch.cos(t).mean(dim=0))
    ss_res_w = (wrap_to_pi(t - p) ** 2).sum(dim=0)
    ss_tot_w = (wrap_to_pi(t - circ_mean) ** 2).sum(dim=0).clamp_min(1e-300)
    r2_angle = float((1 - ss_res_w / ss_tot_w).mean())
    return {
        "r2": r2,
        "r2_abs": abs(r2),
        "r2_angle": r2_angle,
        "mse_rad2": float(((t - p) ** 2).mean()),
    }


def fitness_targets(robot: Robot, n: int, seed: int, inputs: str = "position") -> Tensor:
    """n reachable targets, float64: FK of joint vectors uniform in the limits, as positions
    (n, 3) [m] or (``inputs="pose"``) poses (n, 4, 4).

    The same (robot, n, seed) always gives the same joint vectors, so every model meets the same
    set, and pose predictors the poses whose positions the position predictors meet.
    """
    gen = torch.Generator().manual_seed(int(seed))
    q = robot.sample_q(int(n), generator=gen, dtype=torch.float64)
    return robot.fk_pose(q) if inputs == "pose" else robot.fk(q)


def best_head(robot: Robot, heads: Tensor, targets: Tensor, rot_weight: float = 0.5) -> Tensor:
    """Per target, the head of heads (B, M, n) [rad] (clamped into the limits) with the lowest
    FK error, position [m] + rot_weight x rotation [rad] for poses: (B, n) float64."""
    b, m, n = heads.shape
    q = robot.clamp(heads.to(torch.float64).reshape(b * m, n))
    err_m, rot_rad = pose_errors(robot, q, targets.to(q).repeat_interleave(m, dim=0))
    score = err_m if rot_rad is None else err_m + rot_weight * rot_rad
    pick = score.reshape(b, m).argmin(dim=1)
    return q.reshape(b, m, n)[torch.arange(b), pick]


def fitness_mm(robot: Robot, q_pred: Tensor, targets: Tensor) -> dict[str, float]:
    """Errors of clamped predictions q_pred (B, n) [rad] at targets (B, 3) [m] or (B, 4, 4).

    Returns the position error's mean (the paper's "average fitness"), median and 95th
    percentile [mm], for pose targets the same of the rotation error [deg], and the share of raw
    predictions outside the joint limits.
    """
    q = q_pred.to(torch.float64)
    err_m, rot_rad = pose_errors(robot, robot.clamp(q), targets.to(q))
    err_mm = err_m * 1e3
    out = {
        "fitness_mm": float(err_mm.mean()),
        "fitness_mm_p50": float(err_mm.median()),
        "fitness_mm_p95": float(torch.quantile(err_mm, 0.95)),
    }
    if rot_rad is not None:
        rot_deg = torch.rad2deg(rot_rad)
        out |= {
            "rot_fitness_deg": float(rot_deg.mean()),
            "rot_fitness_deg_p50": float(rot_deg.median()),
            "rot_fitness_deg_p95": float(torch.quantile(rot_deg, 0.95)),
        }
    out["outside_limits_rate"] = float((~robot.within_limits(q)).double().mean())
    return out
