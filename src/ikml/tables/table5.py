"""Table 5 of the paper (one row per method, `table5_row`), and the convergence curves behind its
figures. The one definition of these columns: ``ikml.eval`` writes them to ``table5.csv`` and the
benchmarks print them.

Units: inputs and outputs are millimetres and seconds (``err_mm``, ``time_s``), the units of the
table; the solvers' metres become millimetres in `ikml.result.IKResult.err_mm`.

Definitions (the paper names the columns but not all formulas; ours are these):

- ``method``: ``eval.label`` when given, else the method's name; ``method_name``: the
  method's name (empty in rows written before the column existed).
- ``iterations``: mean iterations per target (summed over pipeline stages and restarts).
- ``best_fitness_mm`` / ``worst_fitness_mm``: min / max final position error over all targets.
- ``best_time_s`` / ``worst_time_s``: min / max per-target wall time (per-target mode);
  ``time_s_p50`` / ``time_s_p99`` its median and 99th percentile. Every time is the whole
  call's, a hybrid's predictor included (batch mode: the call's time / B).
- ``train_time_s``: the training time of the method's learned predictors (from their
  checkpoints' ``meta.json``; summed over a hybrid's predictor stages; empty for methods
  without one).
- ``avg_fitness_mm``: mean final error over the *successful* targets (the paper's "average
  fitness"; it reports values far below its 1 mm threshold, so failures cannot be included).
- ``weighted_fitness_mm``: the geometric mean of the error over the successful targets (floored
  at 1e-16 mm). The paper gives no formula; its weighted column sits orders of magnitude below
  its plain average, as a log-scale mean of errors spanning 1e-15 to 1 mm does. Our reading.
- ``sd_mm``: standard deviation of the final error over all targets (the paper's SD column is of
  the same order as its worst fitness, so it is over all targets, failures included).
- ``avg_time_s``: mean per-target wall time; ``success_rate``: fraction with error < tol and
  inside the limits.
- ``success_rate_reachable`` / ``avg_time_reachable_s``: the same over the targets a strong
  reference solve reaches (sphere targets in the holes the joint limits cut fail for everyone).
- ``targets``: the target kind (``position``, the paper's; ``pose``; ``axis``); for pose and axis
  targets success also needs the rotation error below its tolerance, and ``rot_err_deg_p50`` /
  ``_p95`` / ``worst_rot_err_deg`` give the final rotation error over all targets [deg].
- ``objective``: what ranked the solutions (``eval.objective``: ``speed``, the first found;
  ``closest``, ``posture``, ``manipulability``); ``manipulability_p50``: the median of
  √det(J Jᵀ) (full 6 x n Jacobian) over the successful targets, every row; with ``closest``,
  ``dist_q_current_rad_p50`` / ``_p95``: the joint distance (weighted by ``eval.joint_weights``,
  else 1) of the answer to ``q_current`` over the successful targets [rad]; with
  ``eval.n_solutions``, ``solutions_found``: the mean number of distinct solutions per target.
- paths (``targets`` = ``path``, `path_columns`): ``n_targets`` counts waypoints and the error,
  time and rotation columns are over waypoints; ``success_rate`` is the share of *paths* solved
  completely (every waypoint within tolerance and limits, no flip, every step within
  ``max_step_rad``), ``waypoint_success_rate`` that of waypoints; ``flips`` the steps over the
  bound that the solve flagged, ``silent_flips`` those it did not flag (a bug when not 0);
  ``step_rad_max`` the largest joint step taken between waypoints [rad].
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = [
    "TABLE5_COLUMNS",
    "convergence_curve",
    "objective_columns",
    "pad_histories",
    "path_columns",
    "table5_row",
]

TABLE5_COLUMNS = [
    "method",
    "method_name",
    "mode",
    "robot",
    "targets",
    "n_targets",
    "iterations",
    "best_fitness_mm",
    "worst_fitness_mm",
    "best_time_s",
    "worst_time_s",
    "time_s_p50",
    "time_s_p99",
    "avg_fitness_mm",
    "weighted_fitness_mm",
    "sd_mm",
    "avg_time_s",
    "success_rate",
    "success_rate_reachable",
    "avg_time_reachable_s",
    "err_mm_p50",
    "err_mm_p95",
    "rot_err_deg_p50",
    "rot_err_deg_p95",
    "worst_rot_err_deg",
    "solves_per_s",
    "limit_violations",
    "n_unreachable",
    "time_s",
    "objective",
    "manipulability_p50",
    "dist_q_current_rad_p50",
    "dist_q_current_rad_p95",
    "solutions_found",
    "n_paths",
    "waypoint_success_rate",
    "flips",
    "silent_flips",
    "max_step_rad",
    "step_rad_max",
    "train_time_s",
    "world",
    "self_collision",
    "collision_free",
    "min_distance_mm_p50",
]


def table5_row(
    err_mm: Tensor,
    success: Tensor,
    iterations: Tensor,
    time_s: Tensor,
    limit_ok: Tensor,
    reachable: Tensor | None = None,
    rot_err_deg: Tensor | None = None,
) -> dict[str, float]:
    """The Table 5 columns for one method.

    Args:
        err_mm: (B,) final position error [mm].
        success: (B,) bool, error < tolerance and within limits.
        iterations: (B,) iterations per target.
        time_s: (B,) wall time per target [s] (per-target mode), or a single total (batch mode,
            then the per-target times are total / B).
        limit_ok: (B,) bool, the returned q is within the joint limits.
        reachable: (B,) bool, targets known to have a solution (all when None).
        rot_err_deg: (B,) final rotation error [deg] of pose and axis targets, or None.
    """
    err = err_mm.detach().double().cpu()
    ok = success.detach().cpu().bool()
    its = iterations.detach().double().cpu()
    t = time_s.detach().double().cpu().reshape(-1)
    if t.numel() == 1 and err.numel() > 1:
        t = t.expand(err.numel()) / err.numel()
    n_ok = int(ok.sum())
    nan = math.nan
    reach = torch.ones_like(ok) if reachable is None else reachable.detach().cpu().bool()
    n_reach = int(reach.sum())
    rot = {}
    if rot_err_deg is not None:
        r = rot_err_deg.detach().double().cpu()
        rot = {
            "rot_err_deg_p50": float(r.median()),
            "rot_err_deg_p95": float(torch.quantile(r, 0.95)),
            "worst_rot_err_deg": float(r.max()),
        }
    return {
        "n_targets": int(err.numel()),
        "iterations": float(its.mean()),
        "best_fitness_mm": float(err.min()),
        "worst_fitness_mm": float(err.max()),
        "best_time_s": float(t.min()),
        "worst_time_s": float(t.max()),
        "time_s_p50": float(t.median()),
        "time_s_p99": float(torch.quantile(t, 0.99)),
        "avg_fitness_mm": float(err[ok].mean()) if n_ok else nan,
        "weighted_fitness_mm": float(err[ok].clamp_min(1e-16).log().mean().exp()) if n_ok else nan,
        "sd_mm": float(err.std(unbiased=False)),
        "avg_time_s": float(t.mean()),
        "success_rate": n_ok / err.numel(),
        "success_rate_reachable": int((ok & reach).sum()) / n_reach if n_reach else nan,
        "avg_time_reachable_s": float(t[reach].mean()) if n_reach else nan,
        "err_mm_p50": float(err.median()),
        "err_mm_p95": float(torch.quantile(err, 0.95)),
        **rot,
        "solves_per_s": float(err.numel() / t.sum()) if float(t.sum()) > 0 else nan,
        "limit_violations": int((~limit_ok.cpu().bool()).sum()),
    }


def objective_columns(
    success: Tensor,
    manipulability: Tensor,
    dist_rad: Tensor | None = None,
    solutions_found: Tensor | None = None,
) -> dict[str, float]:
    """The objective columns of one method's row (NaN medians when nothing succeeded).

    Args:
        success: (B,) bool.
        manipulability: (B,) √det(J Jᵀ) of each answer.
        dist_rad: (B,) joint distance of each answer to q_current [rad], or None.
        solutions_found: (B,) distinct solutions found per target, or None.
    """
    ok = success.detach().cpu().bool()

    def over_ok(x: Tensor, q: float) -> float:
        x = x.detach().double().cpu()[ok]
        return float(torch.quantile(x, q)) if x.numel() else math.nan

    out = {"manipulability_p50": over_ok(manipulability, 0.5)}
    if dist_rad is not None:
        out["dist_q_current_rad_p50"] = over_ok(dist_rad, 0.5)
        out["dist_q_current_rad_p95"] = over_ok(dist_rad, 0.95)
    if solutions_found is not None:
        out["solutions_found"] = float(solutions_found.detach().double().cpu().mean())
    return out


def path_columns(
    success: Tensor, flips: Tensor, step_rad: Tensor, max_step_rad: float
) -> dict[str, float]:
    """The path columns, over P paths of T waypoints.

    Args:
        success: (P, T) bool, each waypoint within tolerance and the limits (re-scored).
        flips: (P, T - 1) bool, the steps the solve flagged.
        step_rad: (P, T - 1) the largest joint step between consecutive waypoints [rad],
            measured on the answer.
        max_step_rad: the bound on a step [rad].
    """
    ok = success.detach().cpu().bool()
    flagged = flips.detach().cpu().bool()
    over = step_rad.detach().double().cpu() > max_step_rad
    solved = ok.all(dim=1) & ~flagged.any(dim=1) & ~over.any(dim=1)
    return {
        "n_paths": int(ok.shape[0]),
        "success_rate": float(solved.double().mean()),
        "success_rate_reachable": float(solved.double().mean()),  # reachable by construction
        "waypoint_success_rate": float(ok.double().mean()),
        "flips": int(flagged.sum()),
        "silent_flips": int((over & ~flagged).sum()),
        "max_step_rad": float(max_step_rad),
        "step_rad_max": float(step_rad.detach().double().max()) if step_rad.numel() else 0.0,
    }


def pad_histories(histories: list[Tensor]) -> Tensor:
    """Per-target histories (T_i,) -> (T, B), each padded with its last value (best so far)."""
    t_max = max(h.shape[0] for h in histories)
    out = torch.empty(t_max, len(histories), dtype=torch.float64)
    for j, h in enumerate(histories):
        h = h.detach().double().cpu()
        out[: h.shape[0], j] = h
        out[h.shape[0] :, j] = h[-1]
    return out


def convergence_curve(history_mm: Tensor, success: Tensor | None = None) -> dict[str, list]:
    """Mean and SD of the best-so-far error per iteration, over the successful targets when
    ``success`` is given (the paper averages its convergence graphs over successful runs).

    Args:
        history_mm: (T, B) [mm].
        success: (B,) bool or None.
    """
    h = history_mm.detach().double().cpu()
    if success is not None and bool(success.any()):
        h = h[:, success.cpu().bool()]
    return {
        "iteration": list(range(h.shape[0])),
        "mean_mm": h.mean(dim=1).tolist(),
        "sd_mm": h.std(dim=1, unbiased=False).tolist(),
        "median_mm": h.median(dim=1).values.tolist(),
    }
