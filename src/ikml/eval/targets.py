"""The eval stage's target protocol, the paper's Table 5: targets, reference solve, reachable set.

The targets are sampled, a strong reference solve marks the reachable ones, the collision scene
is built, the method is timed on them, and its row computed.

The paper (section III.B.3): 100 random targets from the workspace sphere, the same for every
method, success = error < 1 mm. Sphere targets that even the reference solve cannot reach are
counted (``n_unreachable``): they fail for every method alike.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig

from ikml.config import build
from ikml.eval.objective import joint_vector
from ikml.eval.timing import solve_batch, solve_per_target
from ikml.files import atomic_path, write_json_atomic
from ikml.objectives import get_objective, manipulability
from ikml.problem import DEFAULT_ROT_TOL_DEG, IKProblem
from ikml.robot import Robot
from ikml.solvers import LevenbergMarquardt, Solver
from ikml.tables.table5 import convergence_curve, objective_columns, table5_row

__all__ = ["eval_scene", "evaluate_targets", "reference_reachable", "reference_solve"]


def reference_solve(
    robot: Robot,
    targets: torch.Tensor,
    tol_mm: float,
    rot_tol_deg: float = DEFAULT_ROT_TOL_DEG,
    scene=None,
):
    """A strong LM (50 iterations, 1 + 16 + 64 + 256 seeds) on the targets: its `IKResult`.
    The targets it does not solve are treated as outside the reachable set (with a collision
    ``scene``: those it finds no collision-free solution of)."""
    strong = LevenbergMarquardt(name="reference", max_iters=50, retries=[16, 64, 256])
    gen = torch.Generator(targets.device).manual_seed(0)
    problem = IKProblem(robot, targets, tol_mm=tol_mm, rot_tol_deg=rot_tol_deg, scene=scene)
    return strong.solve(problem, generator=gen)


def reference_reachable(
    robot: Robot, targets: torch.Tensor, tol_mm: float, rot_tol_deg: float = DEFAULT_ROT_TOL_DEG
) -> torch.Tensor:
    """(B,) bool: the targets `reference_solve` solves."""
    return reference_solve(robot, targets, tol_mm, rot_tol_deg).success


def eval_scene(cfg: DictConfig, robot: Robot):
    """The collision scene of an eval run: the ``world`` group (``world=table_shelf``, a scene of
    conf/world/) or ``eval.world`` (a name, a YAML path or a mapping), ``eval.self_collision``
    and ``eval.collision_margin_m``; None when nothing is checked."""
    from ikml.collision.pack import collision_scene
    from ikml.collision.world import World

    ecfg = cfg.eval
    world = World.from_config(cfg.get("world")) if cfg.get("world") is not None else None
    if world is None and ecfg.get("world") is not None:
        node = ecfg.world
        world = node if isinstance(node, str) else World.from_config(node)
    return collision_scene(robot, robot, world, bool(ecfg.get("self_collision", False)),
                           ecfg.get("collision_margin_m", 0.0))  # fmt: skip


def _collision_columns(scored, cfg: DictConfig) -> dict:
    """Table 5's collision columns: the scene, the share of collision-free answers and their
    median smallest distance [mm]; only ``world`` = "-" without a scene (part of the row key,
    so a method's rows with and without a world sit side by side)."""
    if scored.min_distance_m is None:
        return {"world": "-"}
    world = cfg.get("world")
    name = (world.get("name") if world is not None else None) or cfg.eval.get("world") or "-"
    return {
        "world": str(name) if isinstance(name, str) else "mapping",
        "self_collision": bool(cfg.eval.get("self_collision", False)),
        "collision_free": float(scored.collision_free.double().mean()),
        "min_distance_mm_p50": float(scored.min_distance_m.double().median() * 1000.0),
    }


def _train_time_s(solver: Solver) -> float:
    """The training time [s] of the solver's learned predictors (a hybrid's stages, the solver
    an objective wraps), from their checkpoints' metadata; NaN when it has none."""
    found, todo = [], [solver]
    while todo:
        s = todo.pop()
        todo += list(getattr(s, "stages", ()))
        todo += [w for w in (getattr(s, "inner", None), getattr(s, "solver", None)) if w]
        predictor = getattr(s, "predictor", None)
        meta = getattr(predictor, "meta", None) if predictor is not None else None
        t = (meta or {}).get("metrics", {}).get("train_time_s") if isinstance(meta, dict) else None
        if isinstance(t, int | float):
            found.append(float(t))
    return float(sum(found)) if found else math.nan


def _q_current(robot: Robot, reference, ecfg, device: torch.device) -> torch.Tensor:
    """(B, n) [rad] the arm's current joints for ``closest``: near one solution of each target
    (the reference's answer, its best effort where there is none), off it by Gaussian noise of
    ``eval.noise_rad``, clamped into the limits."""
    gen = torch.Generator().manual_seed(int(ecfg.seed) + 1)
    anchor = reference.q.detach().double().cpu()
    noise = float(ecfg.noise_rad) * torch.randn(anchor.shape, generator=gen, dtype=anchor.dtype)
    return robot.clamp(anchor + noise).to(device)


def evaluate_targets(cfg, robot: Robot, solver: Solver, device, out_dir: Path):
    """The paper's protocol on single targets, by ``solver`` (objective applied): (row, what
    metrics.json keeps, the convergence curve or None)."""
    ecfg = cfg.eval
    objective = ecfg.get("objective", "speed")
    # an objective measured against the arm's current joints: eval gives it a q_current
    needs_now = get_objective(objective, "eval.objective").reference_name == "q_current"
    sampler = build(ecfg.sampler, "eval.sampler")
    targets = sampler.sample(
        robot, int(ecfg.n_targets), generator=torch.Generator().manual_seed(int(ecfg.seed))
    )
    targets = targets.to(device=device, dtype=torch.float64)
    scene = eval_scene(cfg, robot)
    reference = None
    if ecfg.reference_check or needs_now:
        reference = reference_solve(robot, targets, ecfg.tol_mm, ecfg.rot_tol_deg, scene)
    reachable = (
        reference.success
        if ecfg.reference_check
        else torch.ones(targets.shape[0], dtype=torch.bool, device=device)
    )
    q_current = _q_current(robot, reference, ecfg, device) if needs_now else None

    run = (solve_batch if ecfg.batch else solve_per_target)(
        solver, robot, targets, ecfg, q_current, scene
    )
    problem = IKProblem(robot, targets, tol_mm=ecfg.tol_mm, rot_tol_deg=ecfg.rot_tol_deg,
                        scene=scene)  # fmt: skip
    scored = problem.result(run["q"].to(device))
    limit_ok = robot.within_limits(run["q"])
    q_cpu = run["q"].detach().double().cpu()
    dist = found = None
    if q_current is not None:
        weights = joint_vector(cfg, "joint_weights", robot.dof)
        w = (
            torch.ones(robot.dof, dtype=torch.float64)
            if weights is None
            else torch.from_numpy(weights)
        )
        dist = ((q_cpu - q_current.cpu()) ** 2 * w).sum(dim=1).sqrt()
    if run["solutions"] is not None:
        found = (~torch.isnan(run["solutions"].detach().cpu()).any(dim=2)).sum(dim=1)
    row = {
        "method": getattr(solver, "name", type(solver).__name__),
        "mode": "batch" if ecfg.batch else "per_target",
        "robot": robot.name,
        "targets": problem.kind,
        **table5_row(
            scored.err_mm,
            scored.success,
            run["iterations"],
            run["time_s"],
            limit_ok,
            reachable,
            scored.rot_err_deg,
        ),
        "n_unreachable": int((~reachable).sum()),
        "time_s": float(run["time_s"].sum()),
        "train_time_s": _train_time_s(solver),
        "objective": objective,
        **objective_columns(scored.success, manipulability(robot, q_cpu), dist, found),
        **_collision_columns(scored, cfg),
    }
    curve = None
    if run["history_mm"] is not None:
        curve = convergence_curve(run["history_mm"], scored.success.cpu())
        with atomic_path(out_dir / "history_mm.npy") as tmp, tmp.open("wb") as f:
            np.save(f, run["history_mm"].numpy())
        write_json_atomic(out_dir / "convergence.json", curve)
    rot_deg = scored.rot_err_deg
    saved = {
        "targets_m": targets.cpu().tolist(),
        "q": q_cpu.tolist(),
        "err_mm": scored.err_mm.cpu().tolist(),
        "rot_err_deg": None if rot_deg is None else rot_deg.cpu().tolist(),
        "success": scored.success.cpu().tolist(),
        "reachable": reachable.cpu().tolist(),
        "q_current": None if q_current is None else q_current.cpu().tolist(),
        "solutions_found": None if found is None else found.tolist(),
    }
    return row, saved, curve
