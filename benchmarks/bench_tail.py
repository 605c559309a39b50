"""The tail of a learned hybrid's given-seed rounds (issue #28, item 5): ``seed_round_contraction``
on (the default, 0.5) against off (0), side by side.

A hybrid that hands a net's ranked heads to LM one at a time (``seeds_per_round: 1``) gives each
head ``seed_round_iters`` steps. With the contraction rule a head goes on, up to ``max_iters``,
while each step at least halves its best pose score; without it every head stops at the cap and
the next one (then random restarts) takes over. For each hybrid with a checkpoint, on the Panda
and the UR5 (flange poses, q uniform in the limits), at the default tolerance (1 mm / 0.01 rad)
and cuRobo v2's (1e-3 mm / 1e-5 rad): calls of 100 poses (ms per call, median) and one pose per
call (p50 / p99 µs), both variants in turns on every call so a drift of the machine hits both
alike, quiet and with a process burning one core; the ratio on / off, success and iterations.

    python benchmarks/bench_tail.py                  # 20 calls of 100, 800 single poses
    python benchmarks/bench_tail.py --quick          # a smoke run

Prints a table, writes JSON to ``outputs/benchmarks/bench_tail.json``.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch
from _common import core_hog, write_result

import ikml

TOLERANCES = {"default": (1.0, 0.01), "curobo": (1e-3, 1e-5)}  # [mm], [rad]
HYBRIDS = ("ffnn_pose_lm", "knn_pose_lm")
ROBOTS = ("panda", "ur5")
BATCH = 100
KEY = "stages.1.seed_round_contraction"


def judge(robot, q: np.ndarray, poses: np.ndarray, tol_mm: float, tol_rad: float) -> np.ndarray:
    """(B,) whether q meets the poses within the tolerances, by ikml's float64 FK."""
    p = robot.fk_pose(torch.from_numpy(np.ascontiguousarray(q))).numpy()
    err_mm = np.linalg.norm(p[:, :3, 3] - poses[:, :3, 3], axis=1) * 1000
    rel = np.einsum("bji,bjk->bik", poses[:, :3, :3], p[:, :3, :3])
    cos = np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)
    return (err_mm < tol_mm) & (np.arccos(cos) < tol_rad)


def run_case(robot, method: str, tol: str, n_calls: int, n_single: int, load: str) -> list[dict]:
    tol_mm, tol_rad = TOLERANCES[tol]
    variants = {"on": {}, "off": {KEY: 0.0}}
    iks = {v: ikml.IK(method, robot=robot, tol_mm=tol_mm, rot_tol_deg=math.degrees(tol_rad),
                      **kw) for v, kw in variants.items()}  # fmt: skip
    gen = torch.Generator().manual_seed(33)
    poses = robot.fk_pose(robot.sample_q(BATCH * n_calls + n_single, gen)).numpy()
    for ik in iks.values():
        ik(poses[:BATCH], seed=0)  # warm-up (loads, compiles)
    ms = {v: [] for v in iks}
    ok = {v: [] for v in iks}
    iters = {v: [] for v in iks}
    for c in range(n_calls):
        batch = poses[c * BATCH : (c + 1) * BATCH]
        for v, ik in iks.items():
            t0 = time.perf_counter()
            out = ik(batch, seed=c)
            ms[v].append((time.perf_counter() - t0) * 1e3)
            ok[v].append(judge(robot, out.q, batch, tol_mm, tol_rad))
            iters[v].append(np.asarray(out.iterations))
    singles = [np.ascontiguousarray(p[None]) for p in poses[BATCH * n_calls :]]
    us = {v: np.zeros(len(singles)) for v in iks}
    for i, p in enumerate(singles):
        for v, ik in iks.items():
            t0 = time.perf_counter_ns()
            ik(p, seed=i)
            us[v][i] = (time.perf_counter_ns() - t0) / 1e3
    rows = []
    for v in iks:
        it = np.concatenate(iters[v])
        rows.append({
            "robot": robot.name, "method": method, "tolerance": tol, "load": load,
            "contraction": v, "ms_per_call": float(np.median(ms[v])),
            "success": float(np.concatenate(ok[v]).mean()),
            "iterations_mean": float(it.mean()), "iterations_p99": float(np.percentile(it, 99)),
            "one_p50_us": float(np.percentile(us[v], 50)),
            "one_p99_us": float(np.percentile(us[v], 99)),
        })  # fmt: skip
    on, off = rows
    for key in ("ms_per_call", "one_p50_us", "one_p99_us"):
        on[f"x_off_{key}"] = on[key] / off[key]
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=20, help="calls of 100 poses per case")
    parser.add_argument("--single", type=int, default=800, help="one-pose calls per case")
    parser.add_argument("--quick", action="store_true", help="3 calls, 50 single poses")
    parser.add_argument("--no-hog", action="store_true", help="skip the runs with a core hog")
    parser.add_argument("--out", default="outputs/benchmarks/bench_tail.json")
    args = parser.parse_args()
    if args.quick:
        args.calls, args.single = 3, 50
    torch.set_num_threads(1)
    rows, skipped = [], []
    for load in ("quiet",) if args.no_hog else ("quiet", "hog"):
        with core_hog(load == "hog"):
            for name in ROBOTS:
                robot = ikml.load_robot(name)
                for method in HYBRIDS:
                    for tol in TOLERANCES:
                        try:
                            rows += run_case(robot, method, tol, args.calls, args.single, load)
                        except ValueError as exc:  # no checkpoint: the loader's message
                            why = str(exc).splitlines()[0]
                            if load == "quiet" and tol == "default":
                                print(f"  skip {method} on {name}: {why}", flush=True)
                                skipped.append({"robot": name, "method": method, "reason": why})
                            break
    head = (f"{'robot':6s} {'method':13s} {'tol':8s} {'load':5s} {'rule':4s} {'ms/100':>7s} "
            f"{'x off':>6s} {'ok %':>6s} {'iters':>6s} {'it p99':>6s} {'1 p50':>7s} "
            f"{'x off':>6s} {'1 p99':>7s} {'x off':>6s}")  # fmt: skip
    print(head + "\n" + "-" * len(head))
    for r in rows:
        on = r["contraction"] == "on"

        def x(key: str, r=r, on=on) -> str:
            return f"{r[f'x_off_{key}']:6.2f}" if on else f"{'':6s}"

        print(f"{r['robot']:6s} {r['method']:13s} {r['tolerance']:8s} {r['load']:5s} "
              f"{r['contraction']:4s} {r['ms_per_call']:7.2f} {x('ms_per_call')} "
              f"{100 * r['success']:6.1f} {r['iterations_mean']:6.2f} "
              f"{r['iterations_p99']:6.0f} {r['one_p50_us']:7.1f} {x('one_p50_us')} "
              f"{r['one_p99_us']:7.1f} {x('one_p99_us')}")  # fmt: skip
    meta = {"calls": args.calls, "batch": BATCH, "single": args.single,
            "tolerances": {k: {"mm": v[0], "rad": v[1]} for k, v in TOLERANCES.items()},
            "criterion": "solved at the tolerance, judged by ikml's float64 FK",
            "torch_threads": 1}  # fmt: skip
    path = write_result(args.out, {"meta": meta, "rows": rows, "skipped": skipped})
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
