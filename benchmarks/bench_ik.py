"""IK engine benchmark: ikml (compiled kernel and torch path) vs roboticstoolbox, TRAC-IK, pk.

One run, the same reachable targets (FK of joint vectors uniform within the limits) for every
solver, quiet and then again with a background process burning one core. Success is re-checked
here with ikml's float64 FK for every solver: position error < 1 mm (poses: and rotation error
< 0.01 rad), inside the joint limits.

- single: each target solved alone by a solver built once (median and p95 latency), through
  ``solver.solve`` (tensors, `IKResult`) and through `ikml.IK` (numpy arrays in and out);
- batch: one call on B targets (throughput), at 1 and 2 threads;
- rtb ``ik_LM`` (C++) and TRAC-IK (``pytracik``, full pose) have no batch call: their batch
  throughput is their per-target loop.

    python benchmarks/bench_ik.py                        # everything, ~2 minutes on 2 cores
    python benchmarks/bench_ik.py --no-hog --batches 1000,10000
    python benchmarks/bench_ik.py --ckpt-root /tmp/ikp   # + dtnr / nnfknr single targets

Anchors are benchmark-only dependencies: ``pip install -e '.[bench]'``.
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

import ikml
from ikml.problem import IKProblem
from ikml.solvers import LevenbergMarquardt, NewtonRaphson

POS_TOL_MM = 1.0
ROT_TOL_RAD = 0.01


# --------------------------------------------------------------------------- scoring
def _check(robot, q: np.ndarray, targets: torch.Tensor) -> dict:
    """Success re-checked by ikml's FK: < 1 mm (poses: and < 0.01 rad), inside the limits."""
    q_t = torch.as_tensor(np.asarray(q, dtype=np.float64))
    err_m, rot = IKProblem(robot, targets).errors(q_t)
    # 1e-6 rad of slack: TRAC-IK keeps its limits in float32
    ok = (err_m * 1000 < POS_TOL_MM) & robot.within_limits(q_t, tol_rad=1e-6)
    if rot is not None:
        ok &= rot < ROT_TOL_RAD
    return {
        "success_rate": float(ok.double().mean()),
        "err_mm_p50": float(err_m.median() * 1000),
        "limit_violations": int((~robot.within_limits(q_t, tol_rad=1e-6)).sum()),
    }


def _row(solver, mode, batch, threads, load, check, times_s, iters, n) -> dict:
    t = np.asarray(times_s)
    per_target = t / (1 if mode == "single" else n)
    return {
        "solver": solver,
        "mode": mode,
        "batch": batch,
        "threads": threads,
        "load": load,
        "n": n,
        **check,
        "mean_iterations": float(np.mean(iters)) if len(iters) else float("nan"),
        "median_us": float(np.median(per_target) * 1e6),
        "p95_us": float(np.percentile(per_target, 95) * 1e6),
        # a batch is timed several times: its median run
        "solves_per_s": float(n / (np.median(t) if mode == "batch" else t.sum())),
    }


# --------------------------------------------------------------------------- ikml
def ikml_single(solver, robot, targets, rot_tol_deg=1.0, tol_mm=1.0):
    probs = [
        IKProblem(robot, targets[i : i + 1], tol_mm=tol_mm, rot_tol_deg=rot_tol_deg)
        for i in range(targets.shape[0])
    ]
    gens = [torch.Generator().manual_seed(i) for i in range(len(probs))]
    for p in probs[:20]:  # warm-up: compilation, caches
        solver.solve(p, generator=torch.Generator().manual_seed(0))
    qs, its, times = [], [], []
    for i in range(len(probs)):
        start = time.perf_counter()
        # the problem is built inside the timed region: it is part of every call a user makes
        res = solver.solve(
            IKProblem(robot, targets[i : i + 1], tol_mm=tol_mm, rot_tol_deg=rot_tol_deg),
            generator=gens[i],
        )
        times.append(time.perf_counter() - start)
        qs.append(res.q.double())
        its.append(res.iterations)
    return torch.cat(qs).numpy(), torch.cat(its).numpy(), times


def ikml_ik_single(ik, targets):
    """One target per call through `ikml.IK` (numpy in, numpy out: the control-loop API)."""
    arrays = [targets[i : i + 1].numpy() for i in range(targets.shape[0])]
    for a in arrays[:20]:  # warm-up
        ik(a)
    qs, its, times = [], [], []
    for i, a in enumerate(arrays):
        start = time.perf_counter()
        out = ik(a, seed=i)
        times.append(time.perf_counter() - start)
        qs.append(out.q)
        its.append(out.iterations)
    return np.concatenate(qs), np.concatenate(its), times


def ikml_batch(solver, robot, targets, rot_tol_deg=1.0, tol_mm=1.0, repeats=3):
    # warm-up on a batch big enough for the thread pool: its threads start on first use
    warm = IKProblem(robot, targets[:1000], tol_mm=tol_mm, rot_tol_deg=rot_tol_deg)
    solver.solve(warm, generator=torch.Generator().manual_seed(0))
    times = []
    for _ in range(repeats):  # this machine's speed drifts: the median of a few runs
        start = time.perf_counter()
        res = solver.solve(
            IKProblem(robot, targets, tol_mm=tol_mm, rot_tol_deg=rot_tol_deg),
            generator=torch.Generator().manual_seed(1),
        )
        times.append(time.perf_counter() - start)
    return res.q.double().numpy(), res.iterations.numpy(), times


def rtb_rate(robot, targets, seeds, n: int = 300) -> float | None:
    """rtb ik_LM's position solves per second on n targets, or None without rtb: timed next to
    each batch row, so a drift of the machine's speed hits the row and its anchor alike."""
    try:
        _, _, times = rtb_single(robot, targets[:n], seeds[:n], pose=False)
    except ImportError:
        return None
    return n / float(np.sum(times))


# --------------------------------------------------------------------------- anchors
def _dh_rows(robot):
    cfg = robot.source
    if cfg.get("kind") != "dh":
        raise ValueError("the anchors are built from a DH robot")
    return list(zip(cfg["d_mm"], cfg["a_mm"], cfg["alpha_deg"], cfg["limits_deg"]))


def rtb_single(robot, targets, seeds, pose: bool):
    import roboticstoolbox as rtb

    links = [
        rtb.RevoluteDH(d=d / 1000, a=a / 1000, alpha=math.radians(al), qlim=np.deg2rad(lim))
        for d, a, al, lim in _dh_rows(robot)
    ]
    ets = rtb.DHRobot(links).ets()
    if pose:
        mats = targets.numpy()
        mask, tol = np.ones(6), 1e-6
    else:
        mats = np.broadcast_to(np.eye(4), (targets.shape[0], 4, 4)).copy()
        mats[:, :3, 3] = targets.numpy()
        # its residual E = ½‖e‖²: success below 1 mm
        mask, tol = np.array([1, 1, 1, 0, 0, 0], dtype=float), 0.5 * (0.999e-3) ** 2
    s_np = seeds.numpy()
    for i in range(5):
        ets.ik_LM(mats[i], q0=s_np[i], mask=mask, tol=tol)
    qs, its, times = [], [], []
    for i in range(mats.shape[0]):
        start = time.perf_counter()
        sol = ets.ik_LM(mats[i], q0=s_np[i], mask=mask, tol=tol)
        times.append(time.perf_counter() - start)
        qs.append(sol.q)
        its.append(sol.iterations)
    return np.stack(qs), np.asarray(its), times


def _iiwa_urdf(robot) -> str:
    """The DH table as a URDF (joint origins Tz(d) Tx(a) Rx(α) of the previous row)."""
    parts = ['<robot name="dh">', '<link name="base"/>']
    prev = (0.0, 0.0, 0.0)
    rows = _dh_rows(robot)
    for i, (d, a, al, lim) in enumerate(rows):
        pd, pa, pal = prev
        parts.append(f'<link name="l{i + 1}"/>')
        parent = "base" if i == 0 else f"l{i}"
        parts.append(
            f'<joint name="j{i + 1}" type="revolute"><parent link="{parent}"/>'
            f'<child link="l{i + 1}"/><origin xyz="{pa / 1000} 0 {pd / 1000}" '
            f'rpy="{math.radians(pal)} 0 0"/><axis xyz="0 0 1"/>'
            f'<limit lower="{math.radians(lim[0])}" upper="{math.radians(lim[1])}" '
            'effort="1" velocity="1"/></joint>'
        )
        prev = (d, a, al)
    pd, pa, pal = prev
    parts.append('<link name="flange"/>')
    parts.append(
        f'<joint name="flange_fixed" type="fixed"><parent link="l{len(rows)}"/>'
        f'<child link="flange"/><origin xyz="{pa / 1000} 0 {pd / 1000}" '
        f'rpy="{math.radians(pal)} 0 0"/></joint>'
    )
    parts.append("</robot>")
    return "".join(parts)


def tracik_single(robot, poses, seeds):
    import pytracik
    from scipy.spatial.transform import Rotation

    # its defaults: 5 ms timeout, epsilon 1e-5, Speed (the first solution found)
    solver = pytracik.TRAC_IK(
        "base", "flange", _iiwa_urdf(robot), 0.005, 1e-5, pytracik.SolveType.Speed
    )
    mats = poses.numpy()
    quat = Rotation.from_matrix(mats[:, :3, :3]).as_quat()  # x, y, z, w
    s_np = seeds.numpy()
    qs, times = [], []
    for i in range(mats.shape[0]):
        x, y, z = mats[i, :3, 3]
        start = time.perf_counter()
        out = pytracik.ik(solver, s_np[i], x, y, z, *quat[i])
        times.append(time.perf_counter() - start)
        qs.append(np.asarray(out, dtype=np.float64)[1:])  # [status, q...]
    return np.stack(qs), np.zeros(0), times


def head_to_head(robot, targets, seeds, pose: bool, rot_tol_deg: float):
    """Single targets, ikml's LM (kernel), rtb ik_LM and (poses) TRAC-IK timed in turn on
    every target, so a load that comes and goes hits all of them alike.

    Returns {name: (q (n, dof), iterations, times)}.
    """
    import pytracik
    import roboticstoolbox as rtb
    from scipy.spatial.transform import Rotation

    links = [
        rtb.RevoluteDH(d=d / 1000, a=a / 1000, alpha=math.radians(al), qlim=np.deg2rad(lim))
        for d, a, al, lim in _dh_rows(robot)
    ]
    ets = rtb.DHRobot(links).ets()
    n = targets.shape[0]
    if pose:
        mats, mask, tol = targets.numpy(), np.ones(6), 1e-6
        trac = pytracik.TRAC_IK(
            "base", "flange", _iiwa_urdf(robot), 0.005, 1e-5, pytracik.SolveType.Speed
        )
        quat = Rotation.from_matrix(mats[:, :3, :3]).as_quat()
    else:
        mats = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
        mats[:, :3, 3] = targets.numpy()
        mask, tol, trac = np.array([1, 1, 1, 0, 0, 0], dtype=float), 0.5 * (0.999e-3) ** 2, None
    s_np = seeds.numpy()
    solver = LevenbergMarquardt(backend="kernel")
    ik = ikml.IK(solver, rot_tol_deg=rot_tol_deg)
    arrays = [targets[i : i + 1].numpy() for i in range(n)]
    out = {k: ([], [], []) for k in ("ikml", "ik", "rtb", "trac")}
    for i in range(min(20, n)):  # warm-up
        solver.solve(IKProblem(robot, targets[i : i + 1], rot_tol_deg=rot_tol_deg))
        ik(arrays[i])
        ets.ik_LM(mats[i], q0=s_np[i], mask=mask, tol=tol)
    for i in range(n):
        start = time.perf_counter()
        res_ik = ik(arrays[i], seed=i)
        out["ik"][2].append(time.perf_counter() - start)
        out["ik"][0].append(res_ik.q[0])
        out["ik"][1].append(int(res_ik.iterations[0]))
        gen = torch.Generator().manual_seed(i)
        start = time.perf_counter()
        res = solver.solve(
            IKProblem(robot, targets[i : i + 1], rot_tol_deg=rot_tol_deg), generator=gen
        )
        out["ikml"][2].append(time.perf_counter() - start)
        out["ikml"][0].append(res.q[0].double().numpy())
        out["ikml"][1].append(int(res.iterations[0]))
        start = time.perf_counter()
        sol = ets.ik_LM(mats[i], q0=s_np[i], mask=mask, tol=tol)
        out["rtb"][2].append(time.perf_counter() - start)
        out["rtb"][0].append(sol.q)
        out["rtb"][1].append(sol.iterations)
        if trac is not None:
            x, y, z = mats[i, :3, 3]
            start = time.perf_counter()
            q = pytracik.ik(trac, s_np[i], x, y, z, *quat[i])
            out["trac"][2].append(time.perf_counter() - start)
            out["trac"][0].append(np.asarray(q, dtype=np.float64)[1:])
    return {k: (np.stack(v[0]), np.asarray(v[1]), v[2]) for k, v in out.items() if v[2]}


def pk_batch(robot, targets, retries: int = 10):
    import pytorch_kinematics as pk

    ik = pk.PseudoInverseIK(
        robot.chain, num_retries=retries, joint_limits=robot.limits, orientation_weight=0.0
    )
    eye = torch.eye(3, dtype=torch.float64)

    def solve(t):
        tf = pk.Transform3d(pos=t, rot=eye.expand(t.shape[0], 3, 3), dtype=torch.float64)
        sol = ik.solve(tf)
        err = sol.err_pos.clone()
        err[~robot.within_limits(sol.solutions)] = math.inf
        best = err.argmin(dim=1)
        return sol.solutions[torch.arange(t.shape[0]), best], sol.iterations

    solve(targets[:8])
    start = time.perf_counter()
    q, it = solve(targets)
    elapsed = time.perf_counter() - start
    return q.numpy(), np.full(targets.shape[0], it), [elapsed]


# --------------------------------------------------------------------------- the run
def measure(args, robot, load: str) -> list[dict]:
    rows: list[dict] = []
    gen = torch.Generator().manual_seed(args.seed)
    n_max = max(args.batch_sizes)
    q_true = robot.sample_q(n_max, gen)
    pos = robot.fk(q_true)
    poses = robot.fk_pose(q_true)
    seeds = robot.sample_q(n_max, gen)  # the first seed of the anchors that take one
    n1 = args.n_single
    rot_deg = math.degrees(ROT_TOL_RAD)

    def add(name, mode, batch, threads, out, t, n, local=None):
        q, iters, times = out
        row = _row(name, mode, batch, threads, load, _check(robot, q, t[:n]), times, iters, n)
        if local:  # rtb's rate just before and after this row
            row["rtb_local_per_s"] = float(np.mean(local))
            row["x_rtb_local"] = row["solves_per_s"] / row["rtb_local_per_s"]
        rows.append(row)
        print(
            f"  [{load}] {name:26s} {mode:6s} B={batch:<7d} thr={threads} "
            f"success={row['success_rate']:.4f} median={row['median_us']:9.1f} us "
            f"{row['solves_per_s']:10.0f}/s",
            flush=True,
        )

    kernel = {"lm": LevenbergMarquardt(backend="kernel"), "nr": NewtonRaphson(backend="kernel")}
    for name, solver in kernel.items():
        add(f"ikml {name} kernel", "single", 1, 1, ikml_single(solver, robot, pos[:n1]), pos, n1)
    add(
        "ikml lm kernel pose", "single", 1, 1,
        ikml_single(kernel["lm"], robot, poses[:n1], rot_deg), poses, n1,
    )  # fmt: skip
    for name in ("lm", "nr"):
        ik = ikml.IK(kernel[name])
        add(f"ikml.IK {name}", "single", 1, 1, ikml_ik_single(ik, pos[:n1]), pos, n1)
    ik_pose = ikml.IK(kernel["lm"], rot_tol_deg=rot_deg)
    add("ikml.IK lm pose", "single", 1, 1, ikml_ik_single(ik_pose, poses[:n1]), poses, n1)
    torch_lm = LevenbergMarquardt(backend="torch")
    with ikml.kernels.torch_threads(1):
        add("ikml lm torch", "single", 1, 1, ikml_single(torch_lm, robot, pos[:n1]), pos, n1)
    for threads in args.thread_counts:
        for name in ("lm", "nr"):
            solver = kernel[name].__class__(backend="kernel", threads=threads)
            for b in args.batch_sizes:
                before = None if args.skip_rtb else rtb_rate(robot, pos, seeds)
                out = ikml_batch(solver, robot, pos[:b])
                after = None if args.skip_rtb else rtb_rate(robot, pos, seeds)
                local = [r for r in (before, after) if r]
                add(f"ikml {name} kernel", "batch", b, threads, out, pos, b, local)
        pose_lm = LevenbergMarquardt(backend="kernel", threads=threads)
        b = min(10_000, n_max)
        add("ikml lm kernel pose", "batch", b, threads,
            ikml_batch(pose_lm, robot, poses[:b], rot_deg), poses, b)  # fmt: skip
        b = min(10_000, n_max)
        add("ikml lm torch", "batch", b, threads,
            ikml_batch(LevenbergMarquardt(backend="torch", threads=threads), robot, pos[:b]),
            pos, b)  # fmt: skip
    # precision: the same solver at 1 µm
    for tol_mm in (1.0, 1e-3):
        add(f"ikml lm kernel tol={tol_mm:g}mm", "single", 1, 1,
            ikml_single(kernel["lm"], robot, pos[:n1], tol_mm=tol_mm), pos, n1)  # fmt: skip
    if args.ckpt_root:
        for method in ("dtnr", "nnfknr", "knnnr"):
            try:
                solver = ikml.get_solver(method)
                add(f"ikml {method}", "single", 1, 1, ikml_single(solver, robot, pos[:n1]), pos, n1)
                add(f"ikml.IK {method}", "single", 1, 1,
                    ikml_ik_single(ikml.IK(solver), pos[:n1]), pos, n1)  # fmt: skip
            except ValueError as exc:
                print(f"  skip {method}: {exc}")
        # the one-call API, warm: its overhead over solver.solve
        ikml.solve(pos[:1], method="lm")
        times = []
        for i in range(n1):
            start = time.perf_counter()
            ikml.solve(pos[i : i + 1], method="lm", seed=i)
            times.append(time.perf_counter() - start)
        rows.append({"solver": "ikml.solve lm (warm)", "mode": "single", "batch": 1,
                     "threads": 1, "load": load, "n": n1,
                     "median_us": float(np.median(times) * 1e6)})  # fmt: skip
    if not (args.skip_rtb or args.skip_tracik):
        try:
            n_h = args.n_anchor
            for pose, t in ((False, pos), (True, poses)):
                runs = head_to_head(robot, t[:n_h], seeds[:n_h], pose, rot_deg)
                names = {"ikml": "ikml lm kernel", "ik": "ikml.IK lm", "rtb": "rtb ik_LM (C++)",
                         "trac": "TRAC-IK"}  # fmt: skip
                for key, run in runs.items():
                    add(f"{names[key]}{' pose' if pose else ''} (turns)", "single", 1, 1, run, t,
                        n_h)  # fmt: skip
        except ImportError:
            print("  roboticstoolbox-python / pytracik not installed: pip install -e '.[bench]'")
    if not args.skip_rtb:
        try:
            n_rtb = args.n_anchor
            add(
                "rtb ik_LM (C++)",
                "single",
                1,
                1,
                rtb_single(robot, pos[:n_rtb], seeds[:n_rtb], pose=False),
                pos,
                n_rtb,
            )
            add(
                "rtb ik_LM (C++) pose",
                "single",
                1,
                1,
                rtb_single(robot, poses[:n_rtb], seeds[:n_rtb], pose=True),
                poses,
                n_rtb,
            )
        except ImportError:
            print("  roboticstoolbox-python not installed: pip install -e '.[bench]'")
    if not args.skip_tracik:
        try:
            n_tr = args.n_anchor
            add(
                "TRAC-IK pose",
                "single",
                1,
                1,
                tracik_single(robot, poses[:n_tr], seeds[:n_tr]),
                poses,
                n_tr,
            )
        except ImportError:
            print("  pytracik not installed: pip install -e '.[bench]'")
    if not args.skip_pk:
        b = min(1000, n_max)
        add("pk PseudoInverseIK", "batch", b, torch.get_num_threads(), pk_batch(robot, pos[:b]),
            pos, b)  # fmt: skip
    return rows


def _ratios(rows: list[dict]) -> None:
    """Per row: throughput over the rtb anchor of the same load (and TRAC-IK for poses), and
    the slowdown under the core hog."""
    anchor = {}
    for r in rows:
        if r["solver"].startswith(("rtb", "TRAC")):
            anchor[(r["solver"], r["load"])] = r
    quiet = {(r["solver"], r["mode"], r["batch"], r["threads"]): r for r in rows
             if r["load"] == "quiet"}  # fmt: skip
    for r in rows:
        pose = "pose" in r["solver"]
        turns = " (turns)" if r["solver"].endswith("(turns)") else ""
        ref = anchor.get((("TRAC-IK pose" if pose else "rtb ik_LM (C++)") + turns, r["load"]))
        if ref and "solves_per_s" in r:
            r["x_anchor"] = r["solves_per_s"] / ref["solves_per_s"]
            r["latency_vs_anchor"] = r["median_us"] / ref["median_us"]
        base = quiet.get((r["solver"], r["mode"], r["batch"], r["threads"]))
        if r["load"] == "hog" and base and "solves_per_s" in r:
            r["hog_slowdown"] = base["solves_per_s"] / r["solves_per_s"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-single", type=int, default=300, help="targets timed one by one")
    parser.add_argument("--n-anchor", type=int, default=1000, help="targets for rtb / TRAC-IK")
    parser.add_argument("--batches", default="1000,10000,100000")
    parser.add_argument("--threads", default="1,2", help="thread counts of the batch runs")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-hog", action="store_true", help="skip the run with a core hog")
    parser.add_argument("--ckpt-root", default=None, help="IKML_ROOT with checkpoints/")
    parser.add_argument("--skip-rtb", action="store_true")
    parser.add_argument("--skip-tracik", action="store_true")
    parser.add_argument("--skip-pk", action="store_true")
    parser.add_argument("--out", default="outputs/benchmarks/bench_ik.json")
    args = parser.parse_args()
    args.batch_sizes = [int(b) for b in args.batches.split(",")]
    args.thread_counts = [int(t) for t in args.threads.split(",")]
    if args.ckpt_root:
        os.environ["IKML_ROOT"] = args.ckpt_root

    robot = ikml.load_robot("iiwa7")
    rows = measure(args, robot, "quiet")
    if not args.no_hog:
        with core_hog(True):
            rows += measure(args, robot, "hog")
    _ratios(rows)

    head = (
        f"{'solver':28s} {'mode':6s} {'B':>7s} {'thr':>3s} {'load':5s} {'success':>8s} "
        f"{'median us':>10s} {'p95 us':>9s} {'solves/s':>10s} {'x anchor':>9s} {'med/anch':>8s} "
        f"{'hog x':>6s} {'x rtb nearby':>12s}"
    )
    print("\n" + head + "\n" + "-" * len(head))
    for r in rows:
        if "success_rate" not in r:
            print(f"{r['solver']:28s} {r['mode']:6s} {r['batch']:>7d} {r['threads']:>3d} "
                  f"{r['load']:5s} {'':>8s} {r['median_us']:>10.1f}")  # fmt: skip
            continue
        print(
            f"{r['solver']:28s} {r['mode']:6s} {r['batch']:>7d} {r['threads']:>3d} "
            f"{r['load']:5s} {r['success_rate']:>8.4f} {r['median_us']:>10.1f} "
            f"{r['p95_us']:>9.1f} {r['solves_per_s']:>10.0f} {r.get('x_anchor', math.nan):>9.2f} "
            f"{r.get('latency_vs_anchor', math.nan):>8.2f} {r.get('hog_slowdown', math.nan):>6.2f} "
            f"{r.get('x_rtb_local', math.nan):>12.2f}"
        )
    meta = {
        "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "torch": torch.__version__,
        "seed": args.seed,
        "note": "x anchor: throughput / rtb ik_LM (poses: / TRAC-IK) in the same load; "
        "x rtb nearby: batch throughput / rtb's rate timed just before and after the row; "
        "med/anch: median latency / the anchor's; (turns): solvers timed in turn per target",
    }
    out = Path(args.out)
    write_result(out, {"meta": meta, "rows": rows})
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
