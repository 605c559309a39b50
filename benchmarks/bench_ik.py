"""IK engine benchmark: ikml lm / nr vs pytorch-kinematics PseudoInverseIK vs roboticstoolbox ik_LM.

The same reachable targets (FK of uniform joint vectors) and, where the API takes them, the same
first seed per target for every solver, in one run, so the ratios are fair on a noisy machine.
Success = position error < 1 mm AND within the joint limits, re-checked here with ikml's FK for
every solver.

    python benchmarks/bench_ik.py                 # 10,000 targets
    python benchmarks/bench_ik.py --n-targets 2000 --skip-pk

roboticstoolbox-python is a benchmark-only dependency: ``pip install roboticstoolbox-python``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch

import ikml
from ikml.solvers import LevenbergMarquardt, NewtonRaphson
from ikml.types import IKProblem


def _stats(
    robot, q: np.ndarray, targets: torch.Tensor, iters: np.ndarray, time_s: float, n: int
) -> dict:
    q_t = torch.as_tensor(q, dtype=torch.float64)
    err_mm = ((robot.fk(q_t) - targets).norm(dim=-1) * 1000).numpy()
    inside = robot.within_limits(q_t, tol_rad=1e-9).numpy()
    ok = (err_mm < 1.0) & inside
    return {
        "success_rate": float(ok.mean()),
        "err_mm_p50": float(np.median(err_mm)),
        "err_mm_p95": float(np.percentile(err_mm, 95)),
        "limit_violations": int((~inside).sum()),
        "mean_iterations": float(np.mean(iters)),
        "time_s": time_s,
        "solves_per_s": n / time_s,
    }


def run_ikml(solver, robot, targets, seeds, batch: int, gen_seed: int = 0):
    n = targets.shape[0]
    qs, iters = [], []

    def first(i):  # None: the solver draws its own seeds (as many as it likes)
        return None if seeds is None else seeds[i : i + batch]

    solver.solve(
        IKProblem(robot, targets[:batch]),
        first(0),
        generator=torch.Generator().manual_seed(gen_seed),
    )  # warm-up
    start = time.perf_counter()
    for i in range(0, n, batch):
        res = solver.solve(
            IKProblem(robot, targets[i : i + batch]),
            first(i),
            generator=torch.Generator().manual_seed(gen_seed + i),
        )
        qs.append(res.q.double())
        iters.append(res.iterations)
    elapsed = time.perf_counter() - start
    return torch.cat(qs).numpy(), torch.cat(iters).numpy(), elapsed


def run_pk(robot, targets, batch: int, retries: int = 10):
    import pytorch_kinematics as pk

    chain = robot.chain
    ik = pk.PseudoInverseIK(
        chain, num_retries=retries, joint_limits=robot.limits, orientation_weight=0.0
    )  # the position problem; other defaults kept
    n = targets.shape[0]
    eye = torch.eye(3, dtype=torch.float64)

    def solve(t):
        tf = pk.Transform3d(pos=t, rot=eye.expand(t.shape[0], 3, 3), dtype=torch.float64)
        sol = ik.solve(tf)
        err = sol.err_pos.clone()
        err[~robot.within_limits(sol.solutions)] = math.inf
        best = err.argmin(dim=1)
        return sol.solutions[torch.arange(t.shape[0]), best], sol.iterations

    solve(targets[:batch])
    qs, iters = [], []
    start = time.perf_counter()
    for i in range(0, n, batch):
        q, it = solve(targets[i : i + batch])
        qs.append(q)
        iters.append(np.full(q.shape[0], it))
    elapsed = time.perf_counter() - start
    return torch.cat(qs).numpy(), np.concatenate(iters), elapsed


def run_rtb(robot, targets, seeds):
    import roboticstoolbox as rtb
    from spatialmath import SE3

    cfg = robot.source
    links = [
        rtb.RevoluteDH(d=d / 1000, a=a / 1000, alpha=math.radians(al), qlim=np.deg2rad(lim))
        for d, a, al, lim in zip(cfg["d_mm"], cfg["a_mm"], cfg["alpha_deg"], cfg["limits_deg"])
    ]
    ets = rtb.DHRobot(links).ets()
    mask = np.array([1, 1, 1, 0, 0, 0], dtype=float)
    tol = 0.5 * (0.999e-3) ** 2  # its residual E = ½‖e‖²: success below 1 mm
    t_np, s_np = targets.numpy(), seeds.numpy()
    ets.ik_LM(SE3(t_np[0]).A, q0=s_np[0], mask=mask, tol=tol)
    qs, iters = [], []
    start = time.perf_counter()
    for i in range(t_np.shape[0]):
        sol = ets.ik_LM(SE3(t_np[i]).A, q0=s_np[i], mask=mask, tol=tol)
        qs.append(sol.q)
        iters.append(sol.iterations)
    elapsed = time.perf_counter() - start
    return np.stack(qs), np.asarray(iters), elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-targets", type=int, default=10_000)
    parser.add_argument("--n-single", type=int, default=300, help="targets for batch-1 timing")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--skip-pk", action="store_true")
    parser.add_argument("--skip-rtb", action="store_true")
    parser.add_argument("--compile", action="store_true", help="also time lm with compile=True")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    parser.add_argument("--out", default="outputs/benchmarks/bench_ik.json")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    robot = ikml.load_robot("iiwa7")
    gen = torch.Generator().manual_seed(args.seed)
    q_true = robot.sample_q(args.n_targets, gen)
    targets = robot.fk(q_true)
    seeds = robot.sample_q(args.n_targets, gen)  # the first seed of every solver that takes one
    n_single = min(args.n_single, args.n_targets)

    rows: list[dict] = []

    def add(solver: str, batch: int, q, iters, elapsed, n, t=targets):
        row = {
            "solver": solver,
            "batch": batch,
            "n": n,
            **_stats(robot, q, t[:n], iters, elapsed, n),
        }
        rows.append(row)
        print(
            f"  {solver:22s} batch={batch:<6d} success={row['success_rate']:.4f} "
            f"{row['solves_per_s']:9.0f} solves/s",
            flush=True,
        )

    ours = {
        "ikml lm": LevenbergMarquardt(),
        "ikml nr": NewtonRaphson(),
        "ikml lm (no restarts)": LevenbergMarquardt(retries=[]),
    }
    for name, solver in ours.items():
        for batch in (1, 100, args.n_targets):
            n = n_single if batch == 1 else args.n_targets
            q, it, el = run_ikml(solver, robot, targets[:n], seeds[:n], batch)
            add(name, batch, q, it, el, n)
    # single targets with the solver's own seeds: 8 random seeds in lockstep for one target
    q, it, el = run_ikml(LevenbergMarquardt(), robot, targets[:n_single], None, 1)
    add("ikml lm (own seeds)", 1, q, it, el, n_single)
    if args.compile:
        solver = LevenbergMarquardt(compile=True)
        t0 = time.perf_counter()
        run_ikml(solver, robot, targets[:8], seeds[:8], 1)
        print(f"  compile warm-up {time.perf_counter() - t0:.1f} s")
        for batch in (1, args.n_targets):
            n = n_single if batch == 1 else args.n_targets
            q, it, el = run_ikml(solver, robot, targets[:n], seeds[:n], batch)
            add("ikml lm (compiled)", batch, q, it, el, n)

    # full pose: position + orientation, the same joint vectors
    poses = robot.fk_pose(q_true)
    solver = LevenbergMarquardt()
    res = solver.solve(IKProblem(robot, poses[:1]), generator=torch.Generator().manual_seed(0))
    start = time.perf_counter()
    res = solver.solve(IKProblem(robot, poses), seeds, generator=torch.Generator().manual_seed(0))
    el = time.perf_counter() - start
    rows.append(
        {
            "solver": "ikml lm (full pose)",
            "batch": args.n_targets,
            "n": args.n_targets,
            "success_rate": res.success_rate,
            "err_mm_p50": float(res.err_mm.median()),
            "err_mm_p95": float(res.err_mm.quantile(0.95)),
            "rot_err_deg_p95": float(res.rot_err_deg.quantile(0.95)),
            "limit_violations": int((~robot.within_limits(res.q)).sum()),
            "mean_iterations": float(res.iterations.double().mean()),
            "time_s": el,
            "solves_per_s": args.n_targets / el,
        }
    )
    print(f"  full pose: success={res.success_rate:.4f}", flush=True)

    if not args.skip_rtb:
        try:
            q, it, el = run_rtb(robot, targets[: n_single * 4], seeds[: n_single * 4])
            add("rtb ik_LM (C++)", 1, q, it, el, n_single * 4)
        except ImportError:
            print("  roboticstoolbox-python not installed: pip install roboticstoolbox-python")
    if not args.skip_pk:
        for batch in (1, 100, args.n_targets):
            n = min(100, n_single) if batch == 1 else args.n_targets
            q, it, el = run_pk(robot, targets[:n], batch)
            add("pk PseudoInverseIK", batch, q, it, el, n)

    anchor = next((r for r in rows if r["solver"].startswith("rtb")), None)
    print()
    head = (
        f"{'solver':24s} {'batch':>6s} {'n':>6s} {'success':>8s} {'p50 mm':>9s} {'p95 mm':>9s} "
        f"{'iters':>6s} {'solves/s':>10s} {'x rtb':>7s} {'ms/solve':>9s}"
    )
    print(head)
    print("-" * len(head))
    for r in rows:
        ratio = r["solves_per_s"] / anchor["solves_per_s"] if anchor else float("nan")
        print(
            f"{r['solver']:24s} {r['batch']:>6d} {r['n']:>6d} {r['success_rate']:>8.4f} "
            f"{r['err_mm_p50']:>9.2e} {r['err_mm_p95']:>9.2e} {r['mean_iterations']:>6.2f} "
            f"{r['solves_per_s']:>10.0f} {ratio:>7.2f} {1000 / r['solves_per_s']:>9.3f}"
        )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "n_targets": args.n_targets,
        "seed": args.seed,
    }
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    os.replace(tmp, out)
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
