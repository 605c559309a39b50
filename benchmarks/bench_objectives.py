"""IK the way robots use it (issue #18): ikml's objectives, paths and every-solution mode against
TRAC-IK's solve types on the same URDFs and the same targets.

- ``closest`` (panda, iiwa7, full pose): ``q_current`` is the true joint vector plus Gaussian
  noise (``--noise-rad``, 0.3 rad), clamped into the limits; ikml ``objective="closest"`` vs
  TRAC-IK ``Distance`` (5 ms, seeded with ``q_current``). A target counts for ikml when its answer
  solves it and is at least as close to ``q_current`` (joint distance, unit weights) as TRAC-IK's,
  within ``--tie-rad``, or TRAC-IK failed it.
- ``manipulability``: ikml ``objective="manipulability"`` vs TRAC-IK ``Manip1`` (5 ms, seeded with
  a random joint vector); both valued by ``ikml.objectives.manipulability`` (sqrt(det(J J^T)), the
  full 6 x n Jacobian; the same number KDL's Manip1 maximises: det(J J^T) is the same for the
  Jacobian of any reference point and frame). Counts when ikml's value >= TRAC-IK's
  x (1 - ``--tie-rel``), or TRAC-IK failed.
- ``paths`` (panda, full pose): ``--paths`` smooth random joint-space paths of ``--waypoints``
  waypoints (``ikml.eval.sample_joint_paths``), their FK the targets, solved by
  ``ikml.solve_path`` batched over all paths; silent flips = steps above ``--max-step-rad`` not
  flagged in ``path.flips``; complete = every waypoint solved (re-checked by FK), no flip, every
  step under the bound. TRAC-IK ``Distance`` warm-started at each waypoint from its previous
  answer, on the first ``--path-anchor`` paths (5 ms a waypoint: 1000 paths would take 500 s).
- ``n_solutions`` (panda, full pose): ``ikml.solve(..., n_solutions=8, min_distance_rad=0.1)``
  vs TRAC-IK ``Speed`` from 8 random seeds per target; each side's solutions re-checked by FK and
  counted distinct greedily (farther than ``min_distance_rad`` from every one kept, by the
  largest joint difference, as ikml defines distinct).

Success everywhere: < 1 mm and < 0.01 rad by ikml's float64 FK, within the limits (1e-6 rad of
slack: TRAC-IK keeps its limits in float32). Speed ratios are TRAC-IK's time per target over
ikml's (> 1: ikml is faster), for ikml batched (one call on all targets, the best of 3) and single
(``ikml.IK``, one target per call). Every case runs quiet and again with a process burning one
core (``_common.core_hog``).

    pip install -e '.[robots,bench]'
    python benchmarks/bench_objectives.py                    # ~10 min on 2 cores
    python benchmarks/bench_objectives.py --quick            # seconds: a smoke run
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch
from _common import core_hog, write_result
from bench_arms import _urdf_of

import ikml
from ikml.eval import sample_joint_paths
from ikml.problem import IKProblem

POS_TOL_MM = 1.0
ROT_TOL_RAD = 0.01
ROT_TOL_DEG = math.degrees(ROT_TOL_RAD) * (1 - 1e-9)  # ikml's threshold is strict: < 0.01 rad
LIMIT_SLACK_RAD = 1e-6  # TRAC-IK keeps its joint limits in float32
TRACIK_TIMEOUT_S = 0.005  # its default, and the budget of the targets
TRACIK_EPS = 1e-5
SAME_BRANCH_RAD = 0.05  # closest: a miss by less than this is on TRAC-IK's branch


# --------------------------------------------------------------------------- checks
def solved(robot, q: np.ndarray, poses: torch.Tensor) -> np.ndarray:
    """(B,) bool: q (B, n) reaches poses (B, 4, 4) to 1 mm and 0.01 rad within the limits; a
    NaN row is not solved."""
    q = np.asarray(q, dtype=np.float64)
    finite = np.isfinite(q).all(axis=1)
    q_t = torch.as_tensor(np.where(finite[:, None], q, 0.0))
    err_m, rot_rad = IKProblem(robot, poses).errors(q_t)
    inside = robot.within_limits(q_t, tol_rad=LIMIT_SLACK_RAD)
    ok = (err_m * 1000 < POS_TOL_MM) & (rot_rad < ROT_TOL_RAD) & inside
    return ok.numpy() & finite


def manipulability(robot, q: np.ndarray) -> np.ndarray:
    """(B,) sqrt(det(J J^T)) of q (B, n), by ikml's definition (NaN rows give NaN)."""
    q = np.asarray(q, dtype=np.float64)
    finite = np.isfinite(q).all(axis=1)
    m = ikml.objectives.manipulability(robot, torch.as_tensor(np.where(finite[:, None], q, 0.0)))
    m = np.asarray(m, dtype=np.float64)
    return np.where(finite, m, np.nan)


def distinct_count(sols: np.ndarray, min_distance_rad: float) -> int:
    """Greedy count of rows of sols (K, n) farther than min_distance_rad from every row kept
    before them, by the largest joint difference (ikml's definition of distinct)."""
    kept: list[np.ndarray] = []
    for s in sols:
        if all(np.abs(s - k).max() > min_distance_rad for k in kept):
            kept.append(s)
    return len(kept)


# --------------------------------------------------------------------------- TRAC-IK
class TracIK:
    """pytracik on the robot's URDF (the iiwa7: its DH table written as a URDF), one solver per
    solve type, called one target at a time."""

    def __init__(self, robot) -> None:
        import pytracik
        from scipy.spatial.transform import Rotation

        self._pt, self._rot = pytracik, Rotation
        self.text, self.base, self.tip = _urdf_of(robot)
        self._solvers: dict[str, object] = {}

    def solver(self, solve_type: str):
        if solve_type not in self._solvers:
            kind = getattr(self._pt.SolveType, solve_type)
            self._solvers[solve_type] = self._pt.TRAC_IK(
                self.base, self.tip, self.text, TRACIK_TIMEOUT_S, TRACIK_EPS, kind
            )
        return self._solvers[solve_type]

    def poses(self, poses: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """(B, 3) positions and (B, 4) quaternions (x, y, z, w) of poses (B, 4, 4)."""
        mats = poses.numpy()
        return mats[:, :3, 3].copy(), self._rot.from_matrix(mats[:, :3, :3]).as_quat()

    def solve(self, solve_type: str, pos, quat, seed: np.ndarray) -> np.ndarray:
        """One target: (n,) [rad], NaN where TRAC-IK reports no solution."""
        out = np.asarray(self._pt.ik(self.solver(solve_type), seed, *pos, *quat))
        return out[1:] if out[0] > 0 else np.full(seed.shape[0], np.nan)

    def loop(self, solve_type: str, poses: torch.Tensor, seeds: np.ndarray):
        """Each target from its seed: (q (B, n), seconds in all)."""
        pos, quat = self.poses(poses)
        qs = []
        start = time.perf_counter()
        for i in range(pos.shape[0]):
            qs.append(self.solve(solve_type, pos[i], quat[i], seeds[i]))
        return np.stack(qs), time.perf_counter() - start


# --------------------------------------------------------------------------- ikml
REPEATS = 3  # ikml's timings: the best of this many calls (a shared machine's noise is one-sided)


def _timed(fn):
    fn()  # warm: compile, caches, the config
    best = math.inf
    for _ in range(REPEATS):
        start = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - start)
    return out, best


def ikml_batch(arm: str, poses: torch.Tensor, seed: int, **options):
    """One ``ikml.solve`` call on every target: (IKResult, seconds)."""
    kw = dict(method="lm", robot=arm, rot_tol_deg=ROT_TOL_DEG, seed=seed, **options)
    return _timed(lambda: ikml.solve(poses, **kw))


def ikml_single(arm: str, poses: torch.Tensor, per_target: dict | None = None, **options):
    """``ikml.IK`` one target a call: (q (B, n), seconds in all); per_target maps a call keyword
    to a (B, ...) array split by target."""
    ik = ikml.IK("lm", robot=arm, rot_tol_deg=ROT_TOL_DEG, **options)
    mats = poses.numpy()
    per_target = per_target or {}
    ik(mats[:1], **{k: v[:1] for k, v in per_target.items()})
    qs = []
    start = time.perf_counter()
    for i in range(mats.shape[0]):
        out = ik(mats[i : i + 1], seed=i, **{k: v[i : i + 1] for k, v in per_target.items()})
        qs.append(out.q[0])
    return np.stack(qs), time.perf_counter() - start


# --------------------------------------------------------------------------- the cases
def case_closest(args, arm: str, load: str) -> dict:
    robot = ikml.load_robot(arm)
    gen = torch.Generator().manual_seed(args.seed)
    q_true = robot.sample_q(args.n, gen)
    poses = robot.fk_pose(q_true)
    noise = args.noise_rad * torch.randn(q_true.shape, generator=gen, dtype=torch.float64)
    q_cur = robot.clamp(q_true + noise).numpy()
    res, t_batch = ikml_batch(arm, poses, args.seed, objective="closest", q_current=q_cur)
    q_ik = res.q.double().numpy()
    m = min(args.n_anchor, args.n)
    q_single, t_single = ikml_single(arm, poses[:m], {"q_current": q_cur[:m]}, objective="closest")
    q_tr, t_tr = TracIK(robot).loop("Distance", poses[:m], q_cur[:m])

    ok_ik, ok_tr = solved(robot, q_ik, poses), solved(robot, q_tr, poses[:m])
    ok_single = solved(robot, q_single, poses[:m])
    d_ik = np.linalg.norm(q_ik - q_cur, axis=1)
    d_tr = np.linalg.norm(q_tr - q_cur[:m], axis=1)
    d_single = np.linalg.norm(q_single - q_cur[:m], axis=1)
    a_ik, a_tr = d_ik[:m], d_tr
    win = ok_ik[:m] & (~ok_tr | (a_ik <= a_tr + args.tie_rad))
    both = ok_ik[:m] & ok_tr
    same = both & ~win & (a_ik - a_tr < SAME_BRANCH_RAD)
    other = both & ~win & (a_ik - a_tr >= SAME_BRANCH_RAD)
    return {
        "case": "closest",
        "arm": arm,
        "load": load,
        "n": args.n,
        "n_anchor": m,
        "ikml_success": float(ok_ik.mean()),
        "ikml_single_success": float(ok_single.mean()),
        "tracik_success": float(ok_tr.mean()),
        "at_least_as_close": float(win.mean()),
        "single_at_least_as_close": float(
            (ok_single & (~ok_tr | (d_single <= a_tr + args.tie_rad))).mean()
        ),
        "dist_rad_p50_ikml": float(np.median(d_ik[ok_ik])) if ok_ik.any() else math.nan,
        "dist_rad_p50_tracik": float(np.median(d_tr[ok_tr])) if ok_tr.any() else math.nan,
        # where both solved: how much farther ikml's answer is, when it is
        "worst_excess_rad": float((a_ik - a_tr)[both].max()) if both.any() else math.nan,
        # the misses where both solved, by how much: a small excess is the same branch, LM's
        # landing point from q_current short of the manifold's nearest point (TRAC-IK's SQP
        # minimises the distance itself); a large one another branch
        "misses_same_branch": int(same.sum()),
        "same_branch_excess_rad_p50": _p50((a_ik - a_tr)[same]),
        "misses_other_branch": int(other.sum()),
        "other_branch_excess_rad_p50": _p50((a_ik - a_tr)[other]),
        "misses_ikml_failed": int((~ok_ik[:m]).sum()),
        "noise_rad_true_q": float(np.median(np.linalg.norm(q_true.numpy() - q_cur, axis=1))),
        **_speed(t_batch / args.n, t_single / m, t_tr / m),
    }


def case_manip(args, arm: str, load: str) -> dict:
    robot = ikml.load_robot(arm)
    gen = torch.Generator().manual_seed(args.seed + 1)
    poses = robot.fk_pose(robot.sample_q(args.n, gen))
    seeds = robot.sample_q(args.n, gen).numpy()  # TRAC-IK's start (ikml draws its own)
    res, t_batch = ikml_batch(arm, poses, args.seed, objective="manipulability")
    q_ik = res.q.double().numpy()
    m = min(args.n_anchor, args.n)
    q_single, t_single = ikml_single(arm, poses[:m], objective="manipulability")
    q_tr, t_tr = TracIK(robot).loop("Manip1", poses[:m], seeds[:m])

    ok_ik, ok_tr = solved(robot, q_ik, poses), solved(robot, q_tr, poses[:m])
    ok_single = solved(robot, q_single, poses[:m])
    m_ik, m_tr, m_single = (manipulability(robot, q) for q in (q_ik, q_tr, q_single))
    keep = 1 - args.tie_rel
    win = ok_ik[:m] & (~ok_tr | (m_ik[:m] >= m_tr * keep))
    both = ok_ik[:m] & ok_tr
    return {
        "case": "manipulability",
        "arm": arm,
        "load": load,
        "n": args.n,
        "n_anchor": m,
        "ikml_success": float(ok_ik.mean()),
        "ikml_single_success": float(ok_single.mean()),
        "tracik_success": float(ok_tr.mean()),
        "at_least_as_manipulable": float(win.mean()),
        "single_at_least_as_manipulable": float(
            (ok_single & (~ok_tr | (m_single >= m_tr * keep))).mean()
        ),
        "manip_p50_ikml": float(np.median(m_ik[ok_ik])) if ok_ik.any() else math.nan,
        "manip_p50_tracik": float(np.median(m_tr[ok_tr])) if ok_tr.any() else math.nan,
        # where both solved: ikml's value over TRAC-IK's at its worst and median
        "worst_ratio": float((m_ik[:m] / m_tr)[both].min()) if both.any() else math.nan,
        "median_ratio": float(np.median((m_ik[:m] / m_tr)[both])) if both.any() else math.nan,
        "miss_ratio_p50": _p50((m_ik[:m] / m_tr)[both & ~win]),
        "misses_ikml_failed": int((~ok_ik[:m]).sum()),
        **_speed(t_batch / args.n, t_single / m, t_tr / m),
    }


def case_paths(args, load: str) -> dict:
    arm = "panda"
    robot = ikml.load_robot(arm)
    gen = torch.Generator().manual_seed(args.seed + 2)
    q_paths = sample_joint_paths(robot, args.paths, args.waypoints, gen)  # (P, T, n)
    p, t, n = q_paths.shape
    poses = robot.fk_pose(q_paths.reshape(-1, n)).reshape(p, t, 4, 4)
    q0 = q_paths[:, 0].numpy()
    kw = dict(method="lm", robot=arm, max_step_rad=args.max_step_rad, rot_tol_deg=ROT_TOL_DEG)
    path, t_ikml = _timed(lambda: ikml.solve_path(poses, q0, **kw))
    q = np.asarray(path.q, dtype=np.float64)  # (P, T, n)
    flips = np.asarray(path.flips, dtype=bool)  # (P, T-1)
    success = np.asarray(path.success, dtype=bool)  # (P, T)
    ok = solved(robot, q.reshape(-1, n), poses.reshape(-1, 4, 4)).reshape(p, t)
    step = np.abs(np.diff(q, axis=1)).max(axis=2)  # (P, T-1) max joint step [rad]
    silent = (step > args.max_step_rad) & ~flips
    complete = ok.all(axis=1) & ~flips.any(axis=1) & (step <= args.max_step_rad).all(axis=1)

    # TRAC-IK Distance, warm-started at each waypoint from its previous answer
    pa = min(args.path_anchor, p)
    tr = TracIK(robot)
    q_tr = np.empty((pa, t, n))
    start = time.perf_counter()
    for i in range(pa):
        pos, quat = tr.poses(poses[i])
        prev = q0[i]
        for j in range(t):
            q_tr[i, j] = tr.solve("Distance", pos[j], quat[j], prev)
            if np.isfinite(q_tr[i, j]).all():
                prev = q_tr[i, j]  # a failed waypoint: the next one starts from the last answer
    t_tr = time.perf_counter() - start
    ok_tr = solved(robot, q_tr.reshape(-1, n), poses[:pa].reshape(-1, 4, 4)).reshape(pa, t)
    # a failed waypoint (NaN) breaks the path: its steps count as over the bound
    step_tr = np.nan_to_num(np.abs(np.diff(q_tr, axis=1)).max(axis=2), nan=np.inf)
    complete_tr = ok_tr.all(axis=1) & (step_tr <= args.max_step_rad).all(axis=1)
    per_wp, per_wp_tr = t_ikml / (p * t), t_tr / (pa * t)
    return {
        "case": "paths",
        "arm": arm,
        "load": load,
        "n_paths": p,
        "n_waypoints": t,
        "max_step_rad": args.max_step_rad,
        "silent_flips": int(silent.sum()),
        "flagged_flips": int(flips.sum()),
        "success_flag_wrong": int((success & ~ok).sum()),  # flagged solved, FK disagrees
        "complete_paths": float(complete.mean()),
        "waypoints_solved": float(ok.mean()),
        "max_step_rad_seen": float(step.max()),
        "n_paths_tracik": pa,
        "tracik_complete_paths": float(complete_tr.mean()),
        "tracik_steps_over_bound": int((step_tr > args.max_step_rad).sum()),
        "us_per_waypoint_ikml": per_wp * 1e6,
        "us_per_waypoint_tracik": per_wp_tr * 1e6,
        "x_tracik_batch": per_wp_tr / per_wp,
    }


def case_solutions(args, load: str) -> dict:
    arm, k = "panda", 8
    robot = ikml.load_robot(arm)
    gen = torch.Generator().manual_seed(args.seed + 3)
    poses = robot.fk_pose(robot.sample_q(args.n, gen))
    res, t_batch = ikml_batch(
        arm, poses, args.seed, n_solutions=k, min_distance_rad=args.min_distance_rad
    )
    cand = np.asarray(res.solutions, dtype=np.float64)  # (B, K, n), NaN rows unused
    b, _, n = cand.shape
    ok = solved(robot, cand.reshape(-1, n), poses.repeat_interleave(k, 0)).reshape(b, k)
    n_ik = np.array([distinct_count(cand[i][ok[i]], args.min_distance_rad) for i in range(b)])
    n_rows = np.isfinite(cand).all(axis=2).sum(axis=1)  # what ikml says it found

    m = min(args.n_anchor, args.n)
    tr = TracIK(robot)
    pos, quat = tr.poses(poses[:m])
    seeds = robot.sample_q(m * k, gen).numpy().reshape(m, k, n)
    sols = np.empty((m, k, n))
    start = time.perf_counter()
    for i in range(m):
        for j in range(k):
            sols[i, j] = tr.solve("Speed", pos[i], quat[i], seeds[i, j])
    t_tr = time.perf_counter() - start
    ok_tr = solved(robot, sols.reshape(-1, n), poses[:m].repeat_interleave(k, 0)).reshape(m, k)
    n_tr = np.array([distinct_count(sols[i][ok_tr[i]], args.min_distance_rad) for i in range(m)])
    return {
        "case": "n_solutions",
        "arm": arm,
        "load": load,
        "n": b,
        "n_anchor": m,
        "k": k,
        "min_distance_rad": args.min_distance_rad,
        "distinct_mean_ikml": float(n_ik.mean()),
        "distinct_mean_tracik": float(n_tr.mean()),
        "at_least_as_many": float((n_ik[:m] >= n_tr).mean()),
        "rows_not_verified": int((n_rows - n_ik).sum()),  # returned rows that fail the re-check
        **_speed(t_batch / b, math.nan, t_tr / m),
    }


def _p50(x: np.ndarray) -> float:
    return float(np.median(x)) if x.size else math.nan


def _speed(ikml_batch_s: float, ikml_single_s: float, tracik_s: float) -> dict:
    return {
        "us_per_target_ikml_batch": ikml_batch_s * 1e6,
        "us_per_target_ikml_single": ikml_single_s * 1e6,
        "us_per_target_tracik": tracik_s * 1e6,
        "x_tracik_batch": tracik_s / ikml_batch_s,
        "x_tracik_single": tracik_s / ikml_single_s,
    }


# --------------------------------------------------------------------------- the run
# the figure of merit of each case, and the target for it
GOALS = {
    "closest": ("at_least_as_close", 0.95, 10.0),
    "manipulability": ("at_least_as_manipulable", 0.90, 10.0),
    "n_solutions": ("at_least_as_many", 1.0, 10.0),
    "paths": ("complete_paths", 0.99, 50.0),
}


def run_load(args, load: str) -> list[dict]:
    rows = []
    for case in args.cases:
        if case in ("closest", "manipulability"):
            for arm in args.arms:
                fn = case_closest if case == "closest" else case_manip
                rows.append(fn(args, arm, load))
        elif case == "paths":
            rows.append(case_paths(args, load))
        elif case == "n_solutions":
            rows.append(case_solutions(args, load))
        print(f"  [{load}] {rows[-1]['case']} {rows[-1]['arm']}: done", flush=True)
    return rows


def print_table(rows: list[dict]) -> None:
    head = (
        f"{'case':15s} {'arm':6s} {'load':5s} {'metric':24s} {'value':>7s} {'goal':>6s} "
        f"{'ikml us':>9s} {'TRAC us':>9s} {'x TRAC':>7s} {'x single':>8s} {'goal x':>6s}"
    )
    print("\n" + head + "\n" + "-" * len(head))
    for r in rows:
        key, goal, goal_x = GOALS[r["case"]]
        ikml_us = r.get("us_per_target_ikml_batch", r.get("us_per_waypoint_ikml"))
        tr_us = r.get("us_per_target_tracik", r.get("us_per_waypoint_tracik"))
        print(
            f"{r['case']:15s} {r['arm']:6s} {r['load']:5s} {key:24s} {r[key]:>7.3f} "
            f"{goal:>6.2f} {ikml_us:>9.1f} {tr_us:>9.1f} {r['x_tracik_batch']:>7.1f} "
            f"{r.get('x_tracik_single', math.nan):>8.1f} {goal_x:>6.0f}"
        )
    print()
    for r in rows:  # the closing note: where a goal is missed, by how much and why
        key, goal, goal_x = GOALS[r["case"]]
        tag = f"{r['case']} {r['arm']} [{r['load']}]"
        if r[key] < goal and r["case"] == "closest":
            print(
                f"{tag}: {r[key]:.3f} < {goal}: of {r['n_anchor']} targets, "
                f"{r['misses_same_branch']} farther on the same branch (median excess "
                f"{r['same_branch_excess_rad_p50']:.4f} rad over TRAC-IK's), "
                f"{r['misses_other_branch']} on another branch (median excess "
                f"{r['other_branch_excess_rad_p50']:.3f} rad), {r['misses_ikml_failed']} unsolved"
            )
        elif r[key] < goal and r["case"] == "manipulability":
            print(
                f"{tag}: {r[key]:.3f} < {goal}: the misses reach {r['miss_ratio_p50']:.3f} of "
                f"TRAC-IK's value (median), {r['misses_ikml_failed']} unsolved"
            )
        elif r[key] < goal:
            print(f"{tag}: {key} {r[key]:.3f} < {goal}")
        if r["x_tracik_batch"] < goal_x:
            print(f"{tag}: batched speed {r['x_tracik_batch']:.1f}x < {goal_x:.0f}x TRAC-IK's")
    extra = [r for r in rows if r["case"] == "paths"]
    for r in extra:
        print(
            f"paths [{r['load']}]: {r['silent_flips']} silent flips, {r['flagged_flips']} flagged, "
            f"{r['success_flag_wrong']} success flags FK disagrees with; TRAC-IK on "
            f"{r['n_paths_tracik']} paths: {r['tracik_complete_paths']:.3f} complete, "
            f"{r['tracik_steps_over_bound']} steps over the bound or into a failed waypoint"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", default="closest,manipulability,paths,n_solutions")
    parser.add_argument("--arms", default="panda,iiwa7", help="arms of closest/manipulability")
    parser.add_argument("--n", type=int, default=1000, help="targets per case (ikml)")
    parser.add_argument("--n-anchor", type=int, default=300, help="targets for TRAC-IK")
    parser.add_argument("--paths", type=int, default=1000)
    parser.add_argument("--waypoints", type=int, default=100)
    parser.add_argument("--path-anchor", type=int, default=20, help="paths for TRAC-IK")
    parser.add_argument("--max-step-rad", type=float, default=0.3)
    parser.add_argument("--noise-rad", type=float, default=0.3, help="q_current = q + N(0, s)")
    parser.add_argument(
        "--tie-rad", type=float, default=1e-3, help="closest: this much farther still ties"
    )
    parser.add_argument(
        "--tie-rel", type=float, default=1e-3, help="manipulability: relative shortfall that ties"
    )
    parser.add_argument("--min-distance-rad", type=float, default=0.1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-hog", action="store_true", help="skip the run with a core hog")
    parser.add_argument("--quick", action="store_true", help="a tiny run: a smoke test")
    parser.add_argument("--out", default="outputs/benchmarks/bench_objectives.json")
    args = parser.parse_args()
    if args.quick:
        args.n, args.n_anchor, args.paths, args.path_anchor = 40, 10, 20, 2
    args.cases = args.cases.split(",")
    args.arms = args.arms.split(",")
    for case in args.cases:
        if case not in GOALS:
            parser.error(f"--cases: {case!r} is none of {sorted(GOALS)}")

    rows = run_load(args, "quiet")
    if not args.no_hog:
        with core_hog(True):
            rows += run_load(args, "hog")
    print_table(rows)
    meta = {
        "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "torch": torch.__version__,
        "args": {k: v for k, v in vars(args).items()},
        "success": f"< {POS_TOL_MM} mm and < {ROT_TOL_RAD} rad by ikml's FK, within the limits",
        "tracik": f"pytracik, {TRACIK_TIMEOUT_S * 1e3:.0f} ms timeout, eps {TRACIK_EPS}",
        "note": "x TRAC: TRAC-IK's time per target (waypoint) over ikml's, batched; x single: "
        "over ikml.IK one target a call",
    }
    out = Path(args.out)
    write_result(out, {"meta": meta, "rows": rows, "goals": GOALS})
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
