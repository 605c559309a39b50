"""`ikml.solve_path`: IK along a path of targets, warm-started waypoint to waypoint, with every
step that breaks the bound (a branch flip, a jump) reported, never silently taken.

Each waypoint is one batched solve over all paths (P targets), started from the previous
waypoint's joints and ranked by closeness to them (`ikml.solvers.ranked`, ``closest``): Newton
from the current joints stays on their branch when one exists within reach. A path whose step
still exceeds ``max_step_rad``, or whose waypoint fails, is solved again at that waypoint from
more start points (``retry_hypotheses``), still ranked by closeness. What then remains over the
bound is flagged in ``flips``. With ``branches = K`` each path is also solved from up to K
distinct solutions of its first waypoint, and the branch with the fewest flips and failures is
kept (the start nearest ``q0`` among equals).
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ikml.api import as_robot, as_tensor, resolve_method
from ikml.collision.pack import collision_scene
from ikml.inputs import check_q_current, check_seed
from ikml.options import option_float, option_int
from ikml.problem import DEFAULT_ROT_TOL_DEG, DEFAULT_TOL_MM, IKProblem
from ikml.robot import Robot
from ikml.solvers.protocol import Solver, as_method
from ikml.solvers.ranked import MAX_HYPOTHESES, ObjectiveSolver

# the bounds of the count options (each costs time in proportion, past these for nothing)
MAX_BRANCHES = 64
MAX_WAYPOINTS = 1_000_000

__all__ = ["PathResult", "solve_path"]


@dataclass(frozen=True)
class PathResult:
    """IK along paths; leading (P,) absent when one path was given.

    Attributes:
        q: (P, T, n) [rad] joints per waypoint.
        success: (P, T) bool: each waypoint within tolerance and the limits.
        flips: (P, T - 1) bool: the step into waypoint t + 1 is over ``max_step_rad`` (a
            branch change or a jump the bound forbids).
        step_rad: (P, T - 1) [rad] the largest joint step between consecutive waypoints.
        err_mm: (P, T) position error [mm]; rot_err_deg (P, T) or None.
        time_s: wall time of the whole solve [s].
    """

    q: Tensor
    success: Tensor
    flips: Tensor
    step_rad: Tensor
    err_mm: Tensor
    rot_err_deg: Tensor | None
    time_s: float

    @property
    def solved(self) -> Tensor:
        """(P,) bool (or a 0-d bool for one path): every waypoint solved and no flip."""
        return self.success.all(dim=-1) & ~self.flips.any(dim=-1)


def solve_path(
    targets: Tensor | np.ndarray,
    q0: Tensor | np.ndarray,
    method: str | Solver = "lm",
    robot: str | Robot | Mapping = "iiwa7",
    max_step_rad: float = 0.3,
    tol_mm: float = DEFAULT_TOL_MM,
    rot_tol_deg: float = DEFAULT_ROT_TOL_DEG,
    seed: int = 0,
    retry_hypotheses: int = 8,
    branches: int = 4,
    joint_weights: Any = None,
    world: Any = None,
    self_collision: bool = False,
    collision_margin_m: float = 0.0,
    **overrides: Any,
) -> PathResult:
    """Solve IK along paths of targets, each waypoint warm-started from the previous one.

    Args:
        targets: (T, 3 | 4 x 4 | 6) one path, or (P, T, ...) P paths solved together.
        q0: (n,) or (P, n) [rad] the joints at the start of each path.
        method: the refiner: a name from `ikml.available_methods`, or a built `Solver` (then
            ``overrides`` must be empty).
        robot: a robot config name, config mapping or `Robot`.
        max_step_rad: the largest joint step allowed between consecutive waypoints [rad].
        retry_hypotheses: start points of the second try at a waypoint that broke the bound.
        branches: a path that breaks (a flip or a failed waypoint) is solved again from up to
            this many distinct solutions of its first waypoint, and its best branch is kept
            (0: only from q0).
        joint_weights: (n,) weights of the joint distance that ranks the solutions.
        world, self_collision, collision_margin_m: the collision scene, as in `ikml.solve`:
            a waypoint is solved only where it is also collision-free (else it is flagged in
            ``success``, and the path is not ``ok``).
        **overrides: options of the method's config (``max_iters=50``).
    """
    start = time.perf_counter()
    robot_obj, name = as_robot(robot)
    seed = check_seed(seed)
    max_step_rad = option_float("max_step_rad", max_step_rad, 0.0, low_open=True)
    retry_hypotheses = option_int("retry_hypotheses", retry_hypotheses, 1, MAX_HYPOTHESES)
    branches = option_int("branches", branches, 0, MAX_BRANCHES)
    t = as_tensor(targets, "targets")
    single = t.ndim == 2 or (t.ndim == 3 and tuple(t.shape[1:]) == (4, 4))
    paths = t[None] if single else t
    if paths.ndim not in (3, 4) or paths.shape[1] < 1:
        raise ValueError(
            "targets must be (T, 3), (T, 4, 4) or (T, 6) for one path, or (P, T, ...) for P "
            f"paths, got {tuple(t.shape)}"
        )
    p, n_way = paths.shape[0], paths.shape[1]
    if n_way > MAX_WAYPOINTS:
        raise ValueError(
            f"a path has at most {MAX_WAYPOINTS} waypoints (solve longer ones in pieces, each "
            f"from the last one's joints), got {n_way}"
        )
    q_given = as_tensor(q0, "q0").to(torch.float64)
    q_start = q_given[None] if q_given.ndim == 1 else q_given
    if q_start.ndim != 2 or q_start.shape[0] != p:
        raise ValueError(
            f"q0 must be (n,) or (P, n) with P = {p} paths, got {tuple(q_given.shape)}"
        )
    inner = as_method(resolve_method(method, name, **overrides))
    if not inner.tracks_seeds:
        raise ValueError(
            f"solve_path needs a method that lands near its seed (a Newton refiner such as lm, "
            f"or a hybrid ending in one): {inner.name!r} does not keep the branch of the "
            "previous waypoint's joints, so its paths would flip"
        )
    warm = ObjectiveSolver(inner, "closest", n_hypotheses=1, joint_weights=joint_weights)
    wide = ObjectiveSolver(inner, "closest", n_hypotheses=retry_hypotheses,
                           joint_weights=joint_weights)  # fmt: skip
    gen = torch.Generator().manual_seed(seed)
    scene = collision_scene(robot_obj, robot_obj, world, self_collision, collision_margin_m)

    def problem_at(k: int, rows: Tensor | slice) -> IKProblem:
        return IKProblem(robot_obj, paths[rows, k], tol_mm=tol_mm, rot_tol_deg=rot_tol_deg,
                         scene=scene)  # fmt: skip

    check_q_current(robot_obj, q_start, p, q_start.device)
    best = list(_walk(problem_at, torch.arange(p), q_start, n_way, max_step_rad, warm, wide, gen))
    q, ok, err, rot, step = best
    broken = (~ok.all(dim=1)) | (step > max_step_rad).any(dim=1)
    if branches > 0 and bool(broken.any()):
        # the paths that broke from q0: again from other solutions of their first waypoint
        idx = broken.nonzero()[:, 0]
        spread = ObjectiveSolver(inner, "closest", n_hypotheses=max(8, 2 * branches),
                                 n_solutions=branches, joint_weights=joint_weights)  # fmt: skip
        first = spread.solve(problem_at(0, idx), generator=gen, q_current=q_start[idx])
        runs = [tuple(None if x is None else x[idx] for x in best)]
        for k in range(first.solutions.shape[1]):
            cand = first.solutions[:, k]
            # a path without a k-th branch starts from q0 again (it ties with the q0 run)
            start_k = torch.where(torch.isnan(cand), q_start[idx], cand)
            runs.append(_walk(problem_at, idx, start_k, n_way, max_step_rad, warm, wide, gen))
        chosen = _pick(runs, q_start[idx], max_step_rad, robot_obj)
        for i, part in enumerate(chosen):
            if part is not None:
                best[i][idx] = part
    q, ok, err, rot, step = best
    flips = step > max_step_rad
    res = PathResult(q, ok, flips, step, err, rot, time.perf_counter() - start)
    if single:
        res = PathResult(q[0], ok[0], flips[0], step[0], err[0], None if rot is None else rot[0],
                         res.time_s)  # fmt: skip
    return res


def _walk(problem_at, rows: Tensor, q_start: Tensor, n_way: int, max_step_rad: float, warm,
          wide, gen):  # fmt: skip
    """One pass along the paths ``rows`` from q_start (R, n): q (R, T, n), success (R, T),
    err_mm, rot (R, T), step_rad (R, T - 1)."""
    qs, oks, errs, rots = [], [], [], []
    prev = q_start
    for k in range(n_way):
        problem = problem_at(k, rows)
        res = warm.solve(problem, generator=gen, q_current=prev)
        q, ok, err = res.q.double(), res.success, res.err_mm.double()
        rot = None if res.rot_err_deg is None else res.rot_err_deg.double()
        robot = problem.robot
        bad = ~ok | (robot.joint_delta(q, prev).abs().amax(dim=1) > max_step_rad)
        if bool(bad.any()):
            idx = bad.nonzero()[:, 0]
            again = wide.solve(problem_at(k, rows[idx]), generator=gen, q_current=prev[idx])
            # the second try replaces the first where it is better: solved, then the smaller step
            q2, ok2 = again.q.double(), again.success
            step1 = robot.joint_delta(q[idx], prev[idx]).abs().amax(dim=1)
            step2 = robot.joint_delta(q2, prev[idx]).abs().amax(dim=1)
            take = (ok2 & ~ok[idx]) | ((ok2 == ok[idx]) & (step2 < step1))
            pick = idx[take]
            q[pick], ok[pick], err[pick] = q2[take], ok2[take], again.err_mm.double()[take]
            if rot is not None:
                rot[pick] = again.rot_err_deg.double()[take]
        qs.append(q)
        oks.append(ok)
        errs.append(err)
        rots.append(rot)
        # a failed waypoint does not move the warm start: the next one starts where the arm is
        prev = torch.where(ok[:, None], q, prev)
    q_all = torch.stack(qs, dim=1)
    steps = problem.robot.joint_delta(q_all[:, 1:], q_all[:, :-1]).abs().amax(dim=2)
    rot_all = None if rots[0] is None else torch.stack(rots, dim=1)
    return q_all, torch.stack(oks, dim=1), torch.stack(errs, dim=1), rot_all, steps


def _pick(runs: list, q_start: Tensor, max_step_rad: float, robot: Robot):
    """Per path, the run with the fewest failed waypoints and flips; among equals the one whose
    first waypoint is nearest q0 (the first run, q0's own, wins ties)."""
    if len(runs) == 1:
        return runs[0]
    cost = torch.stack([(~ok).sum(1) + (step > max_step_rad).sum(1)
                        for (_, ok, _, _, step) in runs]).double()  # (R, P)  # fmt: skip
    near = torch.stack(
        [(robot.joint_delta(q[:, 0], q_start) ** 2).sum(1) for (q, *_) in runs]
    )  # (R, P)
    # whole steps of cost first; the distance (below 1e3 rad^2 for any arm) breaks ties
    which = (cost * 1e6 + near).argmin(dim=0)  # (P,)
    rows = torch.arange(q_start.shape[0])
    out = []
    for i in range(5):
        parts = [r[i] for r in runs]
        out.append(None if parts[0] is None else torch.stack(parts)[which, rows])
    return tuple(out)
