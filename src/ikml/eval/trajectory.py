"""The eval stage's path protocol (``eval.targets=path``): `ikml.solve_path` on random paths.

Smooth random joint paths, their FK the targets, solved by `ikml.solve_path` with the run's built
solver, scored per waypoint and per path.

A path succeeds when every waypoint is solved, no step is flagged a flip, and every step is
within ``eval.path.max_step_rad`` (`ikml.tables.table5.path_columns`).
"""

from __future__ import annotations

import math

import torch
from omegaconf import DictConfig
from torch import Tensor

from ikml.config import get_float, get_int
from ikml.eval.timing import time_paths
from ikml.objectives import manipulability
from ikml.problem import IKProblem
from ikml.robot import Robot
from ikml.solvers import Solver
from ikml.tables.table5 import objective_columns, path_columns, table5_row
from ikml.targets import TARGET_KINDS

__all__ = ["check_path_options", "evaluate_paths", "sample_joint_paths"]


def sample_joint_paths(
    robot: Robot,
    n_paths: int,
    n_waypoints: int,
    generator: torch.Generator | None = None,
    span_rad: float = 1.0,
    wiggle_rad: float = 0.05,
    margin: float = 0.05,
) -> Tensor:
    """Smooth random joint-space paths inside the limits, whose FK are reachable target paths.

    q(t) = q_a + (q_b - q_a) * smoothstep(t) + wiggle_rad * sin(2π f t + φ), t in [0, 1], with
    q_a uniform in the limits shrunk by ``margin`` of each joint's range at both ends (so the
    sinusoid has room), q_b = q_a + U(-span_rad, span_rad) per joint, f in {1, 2} cycles per
    joint and path, then clamped into the shrunk limits. The joints stay a continuous curve, so
    every path has a solution whose step between waypoints is at most about
    (1.5 span_rad + 2π 2 wiggle_rad) / (n_waypoints - 1).

    Args:
        robot: the arm.
        n_paths, n_waypoints: P >= 1 and T >= 2.
        generator: the source of randomness.
        span_rad: half-width of the uniform joint offset from start to end [rad], >= 0.
        wiggle_rad: the sinusoid's amplitude [rad], >= 0.
        margin: share of each joint's range kept free at both ends, in [0, 0.5).

    Returns:
        (P, T, n) [rad] float64 joint paths.
    """
    p, t = int(n_paths), int(n_waypoints)
    if p != n_paths or p < 1:
        raise ValueError(f"n_paths must be an integer >= 1, got {n_paths!r}")
    if t != n_waypoints or t < 2:
        raise ValueError(f"n_waypoints must be an integer >= 2, got {n_waypoints!r}")
    for name, value in (("span_rad", span_rad), ("wiggle_rad", wiggle_rad)):
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
    if not 0 <= margin < 0.5:
        raise ValueError(f"margin must be in [0, 0.5), got {margin!r}")
    f64 = torch.float64
    lim = robot.limits.to(f64)
    width = lim[:, 1] - lim[:, 0]
    lo, hi = lim[:, 0] + margin * width, lim[:, 1] - margin * width
    n = robot.dof
    u = torch.rand(p, n, generator=generator, dtype=f64)
    q_a = lo + u * (hi - lo)
    offset = (2 * torch.rand(p, n, generator=generator, dtype=f64) - 1) * span_rad
    q_b = torch.minimum(torch.maximum(q_a + offset, lo), hi)
    freq = 1 + torch.randint(0, 2, (p, 1, n), generator=generator).to(f64)
    phase = 2 * math.pi * torch.rand(p, 1, n, generator=generator, dtype=f64)
    s = torch.linspace(0, 1, t, dtype=f64)[None, :, None]  # (1, T, 1)
    smooth = s * s * (3 - 2 * s)
    # the sinusoid starts at 0 so that q(0) = q_a exactly
    wiggle = wiggle_rad * (torch.sin(2 * math.pi * freq * s + phase) - torch.sin(phase))
    q = q_a[:, None] + (q_b - q_a)[:, None] * smooth + wiggle
    return torch.minimum(torch.maximum(q, lo), hi)


def check_path_options(cfg: DictConfig) -> None:
    """The options of ``eval.targets=path`` (ValueError names the bad one)."""
    ecfg = cfg.eval
    objective = ecfg.get("objective", "speed")
    if objective != "speed" or ecfg.get("n_solutions") is not None:
        raise ValueError(
            "eval.targets=path ranks each waypoint by closeness to the previous one: "
            f"eval.objective must be speed and eval.n_solutions null, got {objective!r} "
            f"and {ecfg.get('n_solutions')!r}"
        )
    get_int(cfg, "eval.path.n_waypoints", 2)
    get_float(cfg, "eval.path.max_step_rad", positive=True)
    for key in ("span_rad", "wiggle_rad"):
        if get_float(cfg, f"eval.path.{key}") < 0:
            raise ValueError(f"eval.path.{key} must be >= 0, got {ecfg.path[key]}")
    if ecfg.path.get("kind") not in TARGET_KINDS:
        raise ValueError(
            f"eval.path.kind must be one of {list(TARGET_KINDS)}, got {ecfg.path.get('kind')!r}"
        )


def _targets_of(robot: Robot, q: Tensor, kind: str) -> Tensor:
    """FK of q (N, n) as targets of ``kind``: (N, 3), (N, 4, 4) or (N, 6) (flange z axis)."""
    pose = robot.fk_pose(q)
    if kind == "pose":
        return pose
    if kind == "position":
        return pose[:, :3, 3].contiguous()
    return torch.cat([pose[:, :3, 3], pose[:, :3, 2]], dim=1)


def evaluate_paths(cfg, robot: Robot, solver: Solver, device):
    """The path protocol by the built ``solver``: (row, what metrics.json keeps, None)."""
    from ikml.trajectory import solve_path

    ecfg, pcfg = cfg.eval, cfg.eval.path
    n_paths, n_way, n = int(ecfg.n_targets), int(pcfg.n_waypoints), robot.dof
    gen = torch.Generator().manual_seed(int(ecfg.seed))
    q_paths = sample_joint_paths(robot, n_paths, n_way, gen, float(pcfg.span_rad),
                                 float(pcfg.wiggle_rad))  # fmt: skip
    flat = _targets_of(robot, q_paths.reshape(-1, n), pcfg.kind)
    targets = flat.reshape(n_paths, n_way, *flat.shape[1:]).to(device)
    q0 = q_paths[:, 0].to(device)

    options = dict(
        method=solver,  # built once, with the command line's options: not rebuilt by name
        robot=robot,
        max_step_rad=float(pcfg.max_step_rad),
        tol_mm=float(ecfg.tol_mm),
        rot_tol_deg=float(ecfg.rot_tol_deg),
        seed=int(ecfg.solve_seed),
    )

    def solve(path_targets: Tensor, path_q0: Tensor):
        return solve_path(path_targets, path_q0, **options)

    q, flips, time_s = time_paths(solve, targets, q0, bool(ecfg.batch), int(ecfg.warmup))
    q = q.detach().double().cpu()
    problem = IKProblem(robot, flat.to(device), tol_mm=ecfg.tol_mm, rot_tol_deg=ecfg.rot_tol_deg)
    scored = problem.result(q.reshape(-1, n).to(device))
    step = robot.joint_delta(q[:, 1:], q[:, :-1]).abs().amax(dim=2)  # (P, T - 1), the answer
    success = scored.success.cpu().reshape(n_paths, n_way)
    row = {
        "method": getattr(solver, "name", type(solver).__name__),
        "mode": "batch" if ecfg.batch else "per_target",
        "robot": robot.name,
        "targets": "path",
        **table5_row(
            scored.err_mm,
            scored.success,
            torch.full((n_paths * n_way,), math.nan),  # solve_path reports no iterations
            time_s,
            robot.within_limits(q.reshape(-1, n)),
            None,
            scored.rot_err_deg,
        ),
        "n_unreachable": 0,  # FK of joint paths inside the limits: every waypoint has a solution
        "time_s": float(time_s.sum()),
        "objective": "closest",  # solve_path ranks each waypoint by closeness to the previous
        **objective_columns(scored.success, manipulability(robot, q.reshape(-1, n))),
        **path_columns(success, flips.cpu(), step, float(pcfg.max_step_rad)),
    }
    rot_deg = scored.rot_err_deg
    saved = {
        "targets_m": targets.cpu().tolist(),
        "q": q.tolist(),
        "q_true": q_paths.tolist(),
        "err_mm": scored.err_mm.cpu().reshape(n_paths, n_way).tolist(),
        "rot_err_deg": None if rot_deg is None else rot_deg.cpu().reshape(n_paths, n_way).tolist(),
        "success": success.tolist(),
        "flips": flips.cpu().tolist(),
        "step_rad": step.tolist(),
    }
    return row, saved, None
