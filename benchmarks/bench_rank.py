"""A net's ranking head against ranking its heads by FK (issue #28, item 2), side by side.

``ffnn_pose_lm`` on the Panda's flange poses (q uniform in the limits) three ways, each timed in
turns on the same targets so a drift of the machine hits all alike:

- ``fk net, fk rank``: the net without a ranking head (``checkpoints/panda/ffnn_pose``), its 8
  heads ranked by their FK pose error (the rule before the ranking head);
- ``rank net, fk rank``: the net trained with a ranking head (``--ranked``), ranked by FK all
  the same (what the extra loss term costs the heads);
- ``rank net, learned``: the same net ranked by its own scores (``rank: learned``), no FK.

At the default tolerance (1 mm / 0.01 rad) and at cuRobo v2's (1e-3 mm / 1e-5 rad): 10^4 poses
in one call (µs per target, one thread), calls of 100 (ms per call), one pose per call
(p50 / p99 µs); success judged by ikml's float64 FK; LM iterations; quiet and with a process
burning one core.

    python -m ikml.train robot=panda model=ffnn_pose data=paper model.rank_weight=0.02 \\
        label=ffnn_pose_rank
    python benchmarks/bench_rank.py --ranked ffnn_pose_rank

Prints a table, writes JSON to ``outputs/benchmarks/bench_rank.json``.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from contextlib import contextmanager

import numpy as np
import torch
from _common import core_hog, write_result

import ikml

TOLERANCES = {"default": (1.0, 0.01), "curobo": (1e-3, 1e-5)}  # [mm], [rad]


def judge(robot, q: np.ndarray, poses: np.ndarray, tol_mm: float, tol_rad: float) -> float:
    """The share of q that meets the poses within the tolerances, by ikml's float64 FK."""
    p = robot.fk_pose(torch.from_numpy(np.ascontiguousarray(q))).numpy()
    err_mm = np.linalg.norm(p[:, :3, 3] - poses[:, :3, 3], axis=1) * 1000
    rel = np.einsum("bji,bjk->bik", poses[:, :3, :3], p[:, :3, :3])
    cos = np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)
    return float(((err_mm < tol_mm) & (np.arccos(cos) < tol_rad)).mean())


def variants(base: str, ranked: str) -> dict[str, dict]:
    return {
        "fk net, fk rank": {"stages.0.name": base, "stages.0.rank": "fk"},
        "rank net, fk rank": {"stages.0.name": ranked, "stages.0.rank": "fk"},
        "rank net, learned": {"stages.0.name": ranked, "stages.0.rank": "learned"},
    }


def run(robot, args, tol: str, load: str) -> list[dict]:
    tol_mm, tol_rad = TOLERANCES[tol]
    iks = {k: ikml.IK("ffnn_pose_lm", robot=robot, tol_mm=tol_mm,
                      rot_tol_deg=math.degrees(tol_rad), **kw)
           for k, kw in variants(args.base, args.ranked).items()}  # fmt: skip
    n_big, n_calls, n_one = args.batch, args.calls, args.single
    gen = torch.Generator().manual_seed(77)
    poses = robot.fk_pose(robot.sample_q(n_big + 100 * n_calls + n_one, gen)).numpy()
    for ik in iks.values():
        ik(poses[:100], seed=0)  # loads and compiles
    big = {k: [] for k in iks}
    outs = {}
    for r in range(args.rounds):
        for k, ik in iks.items():
            t0 = time.perf_counter()
            outs[k] = ik(poses[:n_big], seed=r)
            big[k].append(time.perf_counter() - t0)
    calls = {k: [] for k in iks}
    for c in range(n_calls):
        batch = poses[n_big + 100 * c : n_big + 100 * (c + 1)]
        for k, ik in iks.items():
            t0 = time.perf_counter()
            ik(batch, seed=c)
            calls[k].append(time.perf_counter() - t0)
    one = {k: np.zeros(n_one) for k in iks}
    start = n_big + 100 * n_calls
    for i in range(n_one):
        p = np.ascontiguousarray(poses[start + i][None])
        for k, ik in iks.items():
            t0 = time.perf_counter_ns()
            ik(p, seed=i)
            one[k][i] = (time.perf_counter_ns() - t0) / 1e3
    rows = []
    for k in iks:
        it = np.asarray(outs[k].iterations)
        row = {
            "variant": k, "tolerance": tol, "load": load,
            "batch_us_per_target": float(np.median(big[k]) / n_big * 1e6),
            "success": judge(robot, outs[k].q, poses[:n_big], tol_mm, tol_rad),
            "iterations_mean": float(it.mean()), "iterations_p99": float(np.percentile(it, 99)),
            "ms_per_call_100": float(np.median(calls[k]) * 1e3),
            "one_p50_us": float(np.percentile(one[k], 50)),
            "one_p99_us": float(np.percentile(one[k], 99)),
        }  # fmt: skip
        for key in ("batch_us_per_target", "ms_per_call_100", "one_p50_us"):
            row[f"x_{key}"] = row[key] / (rows[0][key] if rows else row[key])
        rows.append(row)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ranked", required=True, help="the checkpoint label with a ranking head")
    parser.add_argument("--base", default="ffnn_pose", help="the checkpoint label without one")
    parser.add_argument("--batch", type=int, default=10_000, help="poses of the one big call")
    parser.add_argument("--rounds", type=int, default=3, help="big calls per variant")
    parser.add_argument("--calls", type=int, default=20, help="calls of 100 poses")
    parser.add_argument("--single", type=int, default=1000, help="one-pose calls")
    parser.add_argument("--quick", action="store_true", help="a smoke run")
    parser.add_argument("--no-hog", action="store_true", help="skip the runs with a core hog")
    parser.add_argument("--out", default="outputs/benchmarks/bench_rank.json")
    args = parser.parse_args()
    if args.quick:
        args.batch, args.rounds, args.calls, args.single = 500, 1, 2, 50
    torch.set_num_threads(1)
    robot = ikml.load_robot("panda")
    rows = []
    with one_thread():
        for load in ("quiet",) if args.no_hog else ("quiet", "hog"):
            with core_hog(load == "hog"):
                for tol in TOLERANCES:
                    rows += run(robot, args, tol, load)
    head = (f"{'tol':8s} {'load':5s} {'variant':18s} {'µs/t 1e4':>8s} {'x':>5s} {'ok %':>7s} "
            f"{'iters':>5s} {'it p99':>6s} {'ms/100':>7s} {'x':>5s} {'1 p50':>6s} {'x':>5s} "
            f"{'1 p99':>6s}")  # fmt: skip
    print(head + "\n" + "-" * len(head))
    for r in rows:
        print(f"{r['tolerance']:8s} {r['load']:5s} {r['variant']:18s} "
              f"{r['batch_us_per_target']:8.2f} {r['x_batch_us_per_target']:5.2f} "
              f"{100 * r['success']:7.2f} {r['iterations_mean']:5.2f} {r['iterations_p99']:6.0f} "
              f"{r['ms_per_call_100']:7.2f} {r['x_ms_per_call_100']:5.2f} {r['one_p50_us']:6.1f} "
              f"{r['x_one_p50_us']:5.2f} {r['one_p99_us']:6.1f}")  # fmt: skip
    meta = {"ranked": args.ranked, "base": args.base, "batch": args.batch, "calls": args.calls,
            "single": args.single, "threads": 1,
            "tolerances": {k: {"mm": v[0], "rad": v[1]} for k, v in TOLERANCES.items()},
            "criterion": "solved at the tolerance, judged by ikml's float64 FK"}  # fmt: skip
    path = write_result(args.out, {"meta": meta, "rows": rows})
    print(f"\nwrote {path}")


@contextmanager
def one_thread():
    """$IKML_NUM_THREADS=1 for the block: every variant's batches on one thread, as its
    one-target calls."""
    before = os.environ.get("IKML_NUM_THREADS")
    os.environ["IKML_NUM_THREADS"] = "1"
    try:
        yield
    finally:
        if before is None:
            os.environ.pop("IKML_NUM_THREADS", None)
        else:
            os.environ["IKML_NUM_THREADS"] = before


if __name__ == "__main__":
    main()
