"""One target per call (issue #28): `ikml.IK`'s median and tail against frankik and TRAC-IK.

Each solver is built once, then called on one target at a time: ``ikml.IK(method, robot=...)``
for ``lm``, ``ffnn_pose_lm``, ``dtnr``, ``nnfknr`` and ``knn_pose_lm`` on the iiwa7 (position
targets), the Panda and the UR5 (flange poses); beside them in the same run

- frankik (Panda only; ``pip install frankik``), an analytic solver: its ``ik`` told q7 and the
  current joints (those that made the target), told q7 only, and ``ik_sample_q7`` (the pose
  alone; its first solution). Its ``fk`` returns the hand TCP but its ``ik`` solves for the
  flange: which frame it solves is checked by FK at the start, and the targets are given to it
  in that frame, so every solver meets the same physical target;
- TRAC-IK (``pytracik``, its defaults: 5 ms, 1e-5, Speed) on the same URDF, from a random seed;
  it has no position mode, so on the iiwa7 it is given the full flange pose that made the target.

Timed "in blocks" (all calls of one solver back to back) and "in turns" (the solvers one after
another on each target, so a drift of the machine's speed hits all alike), quiet and with a
process burning one core (``_common.core_hog``): p50 / p99 / p99.9 / max per call [µs], and the
ratios to ``lm`` of the same robot, mode and load. Every answer is judged here by ikml's float64
FK: < 1 mm (poses: and < 0.01 rad) at the flange, inside the joint limits (1e-6 rad slack).

Also the cuRobo-v2 protocol on the Panda (its ``benchmark/ik_benchmark.py``): calls of 100 poses
solved by ``lm`` and by ``ffnn_pose_lm`` (where its checkpoint is) to 1e-3 mm / 1e-5 rad, success
counted at 5 mm / 0.05 rad, both in turns on the same calls: ms per call; and one pose per call
at the same tolerance: its p99 / p50.

A learned method without a checkpoint (``checkpoints/<robot>/<model>``, under ``--ckpt-root``
when given) is skipped with the loader's message. The issue's targets are a column where given
and a closing list (quiet, both modes).

    pip install -e '.[robots,bench]' frankik
    python benchmarks/bench_latency.py                 # 1000 targets per robot
    python benchmarks/bench_latency.py --quick         # 50 targets: a smoke run
    python benchmarks/bench_latency.py --robots panda --methods lm,frankik --no-hog

Prints the tables, writes JSON to ``outputs/benchmarks/bench_latency.json``.
"""

from __future__ import annotations

import argparse
import gc
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from _common import core_hog, write_result

import ikml
from ikml.problem import IKProblem

POS_TOL_MM = 1.0
ROT_TOL_RAD = 0.01
LIMIT_SLACK_RAD = 1e-6  # TRAC-IK keeps its limits in float32
IKML_METHODS = ("lm", "ffnn_pose_lm", "dtnr", "nnfknr", "knn_pose_lm")
ANCHORS = ("frankik", "tracik")
ROBOTS = {"iiwa7": "position", "panda": "pose", "ur5": "pose"}
WARM = 5  # extra targets, solved before timing (compilation, caches)
FK_TOLD, FK_Q7, FK_SAMPLE = "frankik ik(q7, q_now)", "frankik ik(q7)", "frankik ik_sample_q7"
# cuRobo v2's protocol: solved to 1e-3 mm / 1e-5 rad, counted at 5 mm / 0.05 rad, 100 per call
CUROBO_SOLVE_MM, CUROBO_SOLVE_RAD = 1e-3, 1e-5
CUROBO_SCORE_MM, CUROBO_SCORE_RAD = 5.0, 0.05
CUROBO_BATCH, CUROBO_GPU_MS = 100, 2.60


# --------------------------------------------------------------------------- targets
@dataclass(frozen=True)
class Target:
    """One of issue #28's targets: ``stat`` of ``solver``'s row on ``robot`` (None: any) ``op``
    ``bound``."""

    robot: str | None
    solver: str
    stat: str
    bound: float
    op: str = "<="

    def label(self) -> str:
        unit = {"p50_us": "p50 {}µs", "p99_us": "p99 {}µs", "x_lm_p50": "p50 {}x lm",
                "x_fk_told": "p50 {}x frankik told", "x_fk_sample": "p50 {}x frankik sample",
                "success": "ok {}%", "ms_per_call": "{}ms/call",
                "p99_over_p50": "p99 {}x p50"}[self.stat]  # fmt: skip
        bound = 100 * self.bound if self.stat == "success" else self.bound
        return unit.format(f"{self.op}{bound:g}")

    def met(self, value: float) -> bool:
        if not math.isfinite(value):
            return False
        return value <= self.bound if self.op == "<=" else value >= self.bound


CUROBO_METHODS = ("lm", "ffnn_pose_lm")


def curobo_call(method: str) -> str:
    return f"{method} x100 (cuRobo protocol)"


def curobo_one(method: str) -> str:
    return f"{method} 1 pose (cuRobo tolerance)"


TARGETS = (
    Target("panda", "ffnn_pose_lm", "p50_us", 8.0),
    Target("panda", "ffnn_pose_lm", "p99_us", 30.0),
    Target("panda", "lm", "p50_us", 12.0),
    Target("iiwa7", "lm", "p50_us", 5.0),
    Target("panda", "ffnn_pose_lm", "x_lm_p50", 0.6),
    Target("ur5", "ffnn_pose_lm", "x_lm_p50", 0.6),
    Target("iiwa7", "nnfknr", "x_lm_p50", 0.8),
    Target(None, "dtnr", "x_lm_p50", 1.0),
    Target("panda", "ffnn_pose_lm", "x_fk_told", 2.0),
    Target("panda", "ffnn_pose_lm", "success", 1.0, ">="),
    Target("panda", "lm", "x_fk_sample", 1.0),
    *(Target("panda", curobo_call(m), "ms_per_call", 1.0) for m in CUROBO_METHODS),
    *(Target("panda", curobo_call(m), "success", 1.0, ">=") for m in CUROBO_METHODS),
    *(Target("panda", curobo_one(m), "p99_over_p50", 5.0) for m in CUROBO_METHODS),
)


def targets_of(robot: str, solver: str) -> list[Target]:
    return [t for t in TARGETS if t.solver == solver and t.robot in (None, robot)]


# --------------------------------------------------------------------------- statistics
def latency_stats(times_us: np.ndarray) -> dict[str, float]:
    """p50 / p99 / p99.9 / max / mean of per-call times (n,) [µs] (NaN for none)."""
    t = np.asarray(times_us, dtype=np.float64)
    if t.size == 0:
        return dict.fromkeys(("p50_us", "p99_us", "p99_9_us", "max_us", "mean_us"), math.nan)
    p50, p99, p999 = np.percentile(t, [50, 99, 99.9])
    return {"p50_us": float(p50), "p99_us": float(p99), "p99_9_us": float(p999),
            "max_us": float(t.max()), "mean_us": float(t.mean())}  # fmt: skip


def add_ratios(rows: list[dict[str, Any]]) -> None:
    """Per row, in place: p50 and p99 over ``lm``'s of the same robot, mode and load, and (the
    Panda) p50 over frankik's told q7 and the joints, and over its ``ik_sample_q7``."""
    groups: dict[tuple, dict[str, dict]] = {}
    for r in rows:
        groups.setdefault((r["robot"], r["mode"], r["load"]), {})[r["solver"]] = r
    for group in groups.values():
        lm, told, sample = group.get("lm"), group.get(FK_TOLD), group.get(FK_SAMPLE)
        for r in group.values():
            r["x_lm_p50"] = r["p50_us"] / lm["p50_us"] if lm else math.nan
            r["x_lm_p99"] = r["p99_us"] / lm["p99_us"] if lm else math.nan
            if told:
                r["x_fk_told"] = r["p50_us"] / told["p50_us"]
            if sample:
                r["x_fk_sample"] = r["p50_us"] / sample["p50_us"]


def judge(robot, q: np.ndarray, targets: np.ndarray, tol_mm: float, tol_rad: float) -> np.ndarray:
    """(n,) bool: q (n, dof) [rad] within tol_mm (poses: and tol_rad) of targets (n, 3) or
    (n, 4, 4) [m] by ikml's float64 FK, inside the limits; a NaN row (no answer) fails."""
    q_t = torch.as_tensor(np.asarray(q, dtype=np.float64))
    err_m, rot = IKProblem(robot, torch.as_tensor(targets)).errors(q_t)
    ok = (err_m * 1000 < tol_mm) & robot.within_limits(q_t, tol_rad=LIMIT_SLACK_RAD)
    if rot is not None:
        ok &= rot < tol_rad
    return ok.numpy() & np.isfinite(q).all(axis=1)


# --------------------------------------------------------------------------- solvers
@dataclass
class Runner:
    """One solver on one robot's prepared targets: ``solve(i)`` is the timed call on target i,
    ``answer(raw)`` its joints (dof,) [rad] (NaN: none), ``finish`` a fix-up of all answers
    (n, dof) before judging; ``frame`` / ``criterion`` say what it solves and is judged by."""

    name: str
    solve: Callable[[int], Any]
    answer: Callable[[Any], np.ndarray]
    frame: str
    criterion: str
    finish: Callable[[np.ndarray], np.ndarray] = lambda q: q


def _flange(robot) -> str:
    return robot.source.get("end_link") or "flange"


def _one_line(exc: BaseException, limit: int = 160) -> str:
    text = " ".join(f"{type(exc).__name__}: {exc}".split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def ikml_runner(method: str, robot, singles: list[np.ndarray], criterion: str) -> Runner | str:
    """``ikml.IK(method, robot=robot)`` on ``singles[i]`` (1, ...) with ``seed=i``, or why not
    (a missing checkpoint says so on the first call, which is made here)."""
    try:
        ik = ikml.IK(method, robot=robot)
        ik(singles[-1], seed=0)
    except (ValueError, TypeError, ImportError, OSError) as exc:
        return _one_line(exc)
    return Runner(f"{method}", lambda i: ik(singles[i], seed=i), lambda out: out.q[0],
                  _flange(robot), criterion)  # fmt: skip


def frankik_frame(robot, gen: torch.Generator, n: int = 20) -> tuple[str, np.ndarray, str]:
    """Which frame frankik's ``ik`` solves for, by FK: (frame, offset (4, 4) from the flange to
    it (targets for frankik = flange target @ offset), a sentence saying so). Raises when
    frankik's kinematics are not ikml's Panda's."""
    import frankik

    q = robot.sample_q(n, gen).numpy()
    flange = robot.fk_pose(torch.from_numpy(q)).numpy()
    own = np.stack([frankik.fk(qi) for qi in q])
    offsets = np.linalg.inv(flange) @ own  # its fk's frame in the flange's: one constant?
    tcp = offsets[0]
    if np.abs(offsets - tcp).max() > 1e-9:
        raise ValueError("frankik's fk is not ikml's Panda flange times one fixed offset")
    solved = {}
    for frame, off in (("panda_link8", np.eye(4)), ("hand TCP", tcp)):
        hits = 0
        for qi, fi in zip(q, flange):
            s = frankik.ik(fi @ off, qi, float(qi[6]))
            if np.isfinite(s).all():
                back = robot.fk_pose(torch.from_numpy(s[None])).numpy()[0] @ off
                hits += np.abs(back - fi @ off).max() < 1e-9
        solved[frame] = (hits, off)
    frame = max(solved, key=lambda k: solved[k][0])
    hits, off = solved[frame]
    if hits < n // 2:
        raise ValueError(f"frankik's ik meets neither frame by FK ({solved[frame][0]}/{n})")
    dz_mm = 1000 * tcp[2, 3]
    yaw_deg = math.degrees(math.atan2(tcp[1, 0], tcp[0, 0]))
    note = (f"frankik: fk = flange @ [Rz({yaw_deg:.0f}°), z+{dz_mm:.1f} mm] (the hand TCP); its "
            f"ik solves for {frame} ({hits}/{n} by FK, the other "
            f"{min(v[0] for v in solved.values())}/{n}): given the flange targets"
            f"{'' if frame.startswith('panda_link8') else ' @ that offset'}")  # fmt: skip
    return frame, off, note


def frankik_runners(robot, poses: np.ndarray, q_true: np.ndarray, gen) -> tuple[list, str]:
    """frankik's three calls on the Panda's flange poses (n, 4, 4), in the frame its ``ik``
    solves, q7 and the current joints from the joint vectors q_true (n, 7) that made them."""
    import frankik

    frame, off, note = frankik_frame(robot, gen)
    mats = [np.ascontiguousarray(p @ off) for p in poses]
    q_now = [np.ascontiguousarray(q) for q in q_true]
    q7 = [float(q[6]) for q in q_true]
    crit, checked = "1mm/0.01rad", f"{frame} (FK-checked)"
    nan = np.full(7, np.nan)
    ik, sample = frankik.ik, frankik.ik_sample_q7
    first = lambda sols: sols[0] if len(sols) else nan  # noqa: E731  (its first solution)
    same = lambda q: q  # noqa: E731
    return [
        Runner(FK_TOLD, lambda i: ik(mats[i], q_now[i], q7[i]), same, checked, crit),
        Runner(FK_Q7, lambda i: ik(mats[i], None, q7[i]), same, checked, crit),
        Runner(FK_SAMPLE, lambda i: sample(mats[i]), first, checked, crit),
    ], note


def tracik_runner(robot, poses: np.ndarray, seeds: np.ndarray, criterion: str) -> Runner:
    """TRAC-IK (bench_arms' solver: its defaults, the same URDF, its FK checked against
    ikml's) on flange poses (n, 4, 4) from seeds (n, dof); continuous joints wrapped after."""
    import pytracik
    from bench_arms import _tracik_solver, _wrap_continuous
    from scipy.spatial.transform import Rotation

    solver, fk_dev_m = _tracik_solver(robot)
    if fk_dev_m > 1e-6:
        raise ValueError(f"TRAC-IK's FK differs from ikml's by {fk_dev_m:.1e} m")
    quat = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # x, y, z, w
    args = [(seeds[i], *poses[i, :3, 3].tolist(), *quat[i].tolist()) for i in range(len(poses))]
    return Runner("TRAC-IK", lambda i: pytracik.ik(solver, *args[i]), lambda sol: sol[1:],
                  f"{_flange(robot)} (URDF)", criterion,
                  lambda q: _wrap_continuous(robot, q)[0])  # fmt: skip


# --------------------------------------------------------------------------- timing
def _run(runners: list[Runner], order: list[tuple[int, int]], n: int, dof: int):
    """Calls (runner k, target i) in ``order``: times (K, n) [µs], answers (K, n, dof)."""
    clock = time.perf_counter_ns
    times = np.zeros((len(runners), n))
    qs = np.full((len(runners), n, dof), np.nan)
    for k, i in order:
        r = runners[k]
        t0 = clock()
        raw = r.solve(i)
        times[k, i] = (clock() - t0) / 1000
        q = np.asarray(r.answer(raw), dtype=np.float64)
        if q.shape == (dof,):
            qs[k, i] = q
    return times, qs


def measure(robot, runners: list[Runner], targets: np.ndarray, load: str) -> list[dict]:
    """Both modes on the first n targets (the rest warm the solvers up): a row per solver."""
    n, dof = len(targets) - WARM, robot.dof
    for r in runners:
        for i in range(n, n + WARM):
            r.solve(i)
    k_all = range(len(runners))
    orders = {"blocks": [(k, i) for k in k_all for i in range(n)],
              "turns": [(k, i) for i in range(n) for k in k_all]}  # fmt: skip
    tol = (POS_TOL_MM, ROT_TOL_RAD)
    rows = []
    for mode, order in orders.items():
        times, qs = _run(runners, order, n, dof)
        for k, r in enumerate(runners):
            ok = judge(robot, r.finish(qs[k]), targets[:n], *tol)
            rows.append({"robot": robot.name, "solver": r.name, "mode": mode, "load": load,
                         "n": n, "success": float(ok.mean()), **latency_stats(times[k]),
                         "frame": r.frame, "criterion": r.criterion})  # fmt: skip
    return rows


def curobo_protocol(robot, n: int, gen: torch.Generator, load: str, methods,
                    skip: Callable[[str, str], None]) -> list[dict]:  # fmt: skip
    """cuRobo v2's protocol with each of ``methods`` that `CUROBO_METHODS` holds: calls of 100
    Panda poses (ms per call; the methods in turns on each call, so a drift of the machine hits
    all alike) and one pose per call (p50 / p99), solved to 1e-3 mm / 1e-5 rad, counted at
    5 mm / 0.05 rad."""
    iks = {}
    for m in (m for m in CUROBO_METHODS if m in methods):
        try:
            iks[m] = ikml.IK(m, robot=robot, tol_mm=CUROBO_SOLVE_MM,
                             rot_tol_deg=math.degrees(CUROBO_SOLVE_RAD))  # fmt: skip
            iks[m](robot.fk_pose(robot.sample_q(1, gen)).numpy(), seed=0)  # loads it
        except (ValueError, FileNotFoundError) as exc:
            iks.pop(m, None)
            skip(curobo_call(m), _one_line(exc))
    if not iks:
        return []
    n_calls = max(3, n // CUROBO_BATCH)
    poses = robot.fk_pose(robot.sample_q(CUROBO_BATCH * (n_calls + 1), gen)).numpy()
    batches = poses.reshape(n_calls + 1, CUROBO_BATCH, 4, 4)
    for ik in iks.values():
        ik(batches[-1], seed=0)  # warm-up
    ms = {m: [] for m in iks}
    oks = {m: [] for m in iks}
    for c in range(n_calls):
        for m, ik in iks.items():
            t0 = time.perf_counter()
            out = ik(batches[c], seed=c)
            ms[m].append((time.perf_counter() - t0) * 1000)
            oks[m].append(judge(robot, out.q, batches[c], CUROBO_SCORE_MM, CUROBO_SCORE_RAD))
    crit = f"solve {CUROBO_SOLVE_MM:g}mm/{CUROBO_SOLVE_RAD:g}rad, count 5mm/0.05rad"
    rows = [
        {"robot": robot.name, "solver": curobo_call(m), "mode": "batch", "load": load,
         "n": n_calls * CUROBO_BATCH, "success": float(np.concatenate(oks[m]).mean()),
         "ms_per_call": float(np.median(ms[m])), "ms_per_call_max": float(np.max(ms[m])),
         "calls": n_calls, "curobo_v2_gpu_ms": CUROBO_GPU_MS, "criterion": crit}
        for m in iks
    ]  # fmt: skip
    singles = [np.ascontiguousarray(p[None]) for p in poses[:n]]
    clock = time.perf_counter_ns
    for m, ik in iks.items():
        for p in singles[:WARM]:
            ik(p, seed=0)
        times, qs = np.zeros(len(singles)), []
        for i, p in enumerate(singles):
            t0 = clock()
            out = ik(p, seed=i)
            times[i] = (clock() - t0) / 1000
            qs.append(out.q[0])
        ok = judge(robot, np.stack(qs), poses[:n], CUROBO_SCORE_MM, CUROBO_SCORE_RAD)
        stats = latency_stats(times)
        rows.append({"robot": robot.name, "solver": curobo_one(m), "mode": "blocks",
                     "load": load, "n": len(singles), "success": float(ok.mean()), **stats,
                     "p99_over_p50": stats["p99_us"] / stats["p50_us"],
                     "criterion": crit})  # fmt: skip
    return rows


def run_robot(name: str, robot, args, skipped: list[dict]) -> tuple[list, list, list[str]]:
    """Every solver asked for on one robot, quiet and (unless --no-hog) with the core hog:
    (rows, cuRobo-protocol rows, notes)."""
    kind = ROBOTS.get(name, "pose")
    gen = torch.Generator().manual_seed(args.seed)
    q_true = robot.sample_q(args.n + WARM, gen)
    poses = robot.fk_pose(q_true).numpy()
    targets = poses if kind == "pose" else robot.fk(q_true).numpy()
    seeds = robot.sample_q(args.n + WARM, gen).numpy()  # TRAC-IK's starts
    singles = [np.ascontiguousarray(t[None]) for t in targets]
    crit = "1mm/0.01rad" if kind == "pose" else "1mm"
    runners, notes = [], []

    def skip(solver: str, why: str) -> None:
        print(f"  skip {solver} on {name}: {why}", flush=True)
        skipped.append({"robot": name, "solver": solver, "reason": why})

    for method in (m for m in args.methods if m in IKML_METHODS):
        r = ikml_runner(method, robot, singles, crit)
        if isinstance(r, str):
            skip(method, r)
        else:
            runners.append(r)
    if "frankik" in args.methods and name == "panda":
        try:
            fk_runners, note = frankik_runners(robot, poses, q_true.numpy(), gen)
            runners += fk_runners
            notes.append(note)
            print(f"  {note}", flush=True)
        except (ImportError, ValueError) as exc:
            skip("frankik", "not installed: pip install frankik"
                 if isinstance(exc, ImportError) else _one_line(exc))  # fmt: skip
    if "tracik" in args.methods:
        try:
            tr_crit = crit if kind == "pose" else "1mm (given the full pose)"
            runners.append(tracik_runner(robot, poses, seeds, tr_crit))
        except ImportError:
            skip("TRAC-IK", "pytracik not installed: pip install -e '.[bench]'")
        except ValueError as exc:
            skip("TRAC-IK", _one_line(exc))
    rows, proto = [], []
    loads = ("quiet",) if args.no_hog else ("quiet", "hog")
    for load in loads:
        with core_hog(load == "hog"):
            t0 = time.perf_counter()
            if runners:
                rows += measure(robot, runners, targets, load)
            if name == "panda":
                proto += curobo_protocol(robot, args.n, torch.Generator().manual_seed(7), load,
                                         args.methods, skip)  # fmt: skip
            print(f"  {name} {load}: {time.perf_counter() - t0:.1f} s", flush=True)
    return rows, proto, notes


# --------------------------------------------------------------------------- output
def _f(x: Any, spec: str, width: int) -> str:
    return f"{x:{width}{spec}}" if isinstance(x, (int, float)) and math.isfinite(x) else " " * (
        width - 1) + "-"  # fmt: skip


def print_rows(rows: list[dict]) -> None:
    head = (f"{'robot':6s} {'solver':22s} {'mode':6s} {'load':5s} {'ok %':>6s} {'p50':>8s} "
            f"{'p99':>8s} {'p99.9':>8s} {'max':>8s} {'x lm50':>6s} {'x lm99':>6s}  "
            f"{'frame':24s} {'criterion':26s} target")  # fmt: skip
    print("\none target per call [µs]; x lm: over lm's p50 / p99 in the same robot, mode, load")
    print(head + "\n" + "-" * len(head))
    for r in rows:
        tg = " ".join(t.label() for t in targets_of(r["robot"], r["solver"]))
        print(
            f"{r['robot']:6s} {r['solver']:22s} {r['mode']:6s} {r['load']:5s} "
            f"{_f(100 * r['success'], '.1f', 6)} {_f(r['p50_us'], '.1f', 8)} "
            f"{_f(r['p99_us'], '.1f', 8)} {_f(r['p99_9_us'], '.1f', 8)} "
            f"{_f(r['max_us'], '.1f', 8)} {_f(r['x_lm_p50'], '.2f', 6)} "
            f"{_f(r['x_lm_p99'], '.2f', 6)}  {r['frame']:24s} {r['criterion']:26s} {tg}"
        )


def print_protocol(rows: list[dict]) -> None:
    if not rows:
        return
    print(f"\ncuRobo v2 protocol, Panda ({rows[0]['criterion']}); cuRobo v2 on a GPU: "
          f"{CUROBO_GPU_MS} ms per call of {CUROBO_BATCH}")  # fmt: skip
    for r in rows:
        if r["mode"] == "batch":
            print(f"  {r['solver']:36s} {r['load']:5s} {r['calls']} calls of {CUROBO_BATCH}: "
                  f"{r['ms_per_call']:.2f} ms per call (p50; max {r['ms_per_call_max']:.2f}), "
                  f"{100 * r['success']:.1f} % solved")  # fmt: skip
        else:
            print(f"  {r['solver']:36s} {r['load']:5s} one pose per call: p50 "
                  f"{r['p50_us']:.1f} µs, p99 {r['p99_us']:.1f} µs, "
                  f"p99/p50 {r['p99_over_p50']:.1f}, "
                  f"{100 * r['success']:.1f} % solved")  # fmt: skip


def check_targets(rows: list[dict]) -> list[dict]:
    """Every target whose row was measured, quiet: its value and whether it is met, per mode."""
    out = []
    for t in TARGETS:
        for r in rows:
            if r["load"] != "quiet" or r["solver"] != t.solver or t.robot not in (None, r["robot"]):
                continue
            value = r.get(t.stat, math.nan)
            out.append({"target": t.label(), "robot": r["robot"], "solver": t.solver,
                        "mode": r["mode"], "value": value, "met": t.met(value)})  # fmt: skip
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=1000, help="targets per robot")
    parser.add_argument("--quick", action="store_true", help="n=50: a smoke run")
    parser.add_argument("--no-hog", action="store_true", help="skip the runs with a core hog")
    parser.add_argument("--robots", default=",".join(ROBOTS), help="comma-separated")
    parser.add_argument(
        "--methods",
        default=",".join(IKML_METHODS + ANCHORS),
        help=f"comma-separated, of {', '.join(IKML_METHODS + ANCHORS)}",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--ckpt-root", default=None, help="IKML_ROOT with checkpoints/")
    parser.add_argument("--out", type=Path, default=Path("outputs/benchmarks/bench_latency.json"))
    args = parser.parse_args()
    if args.quick:
        args.n = 50
    if args.n < 1:
        parser.error(f"--n must be >= 1, got {args.n}")
    args.methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    bad = sorted(set(args.methods) - set(IKML_METHODS + ANCHORS))
    if bad:
        parser.error(f"unknown --methods {bad}; choose from {list(IKML_METHODS + ANCHORS)}")
    robots = {}
    for name in (r.strip() for r in args.robots.split(",") if r.strip()):
        try:
            robots[name] = ikml.load_robot(name)
        except (ValueError, ImportError) as exc:
            parser.error(f"--robots {name}: {_one_line(exc, 300)}")
    if args.ckpt_root:
        os.environ["IKML_ROOT"] = args.ckpt_root
    torch.set_num_threads(1)  # one target per call: one thread, as the kernels use below 256

    rows, proto, notes, skipped = [], [], [], []
    for name, robot in robots.items():
        print(f"{name} ({ROBOTS.get(name, 'pose')} targets, n={args.n})", flush=True)
        gc.collect()
        r, p, nt = run_robot(name, robot, args, skipped)
        rows += r
        proto += p
        notes += nt
    add_ratios(rows)
    print_rows(rows)
    print_protocol(proto)
    checks = check_targets(rows + proto)
    if checks:
        print("\nissue #28's targets (quiet):")
        for c in checks:
            print(f"  {c['robot']:6s} {c['solver']:28s} {c['mode']:6s} {c['target']:24s} "
                  f"{_f(c['value'], '.3g', 8)}  {'met' if c['met'] else 'MISSED'}")  # fmt: skip
    for s in skipped:
        print(f"skipped {s['solver']} on {s['robot']}: {s['reason']}")
    meta = {"n": args.n, "seed": args.seed, "torch_threads": 1, "robots": list(robots),
            "methods": args.methods, "notes": notes,
            "criterion": "ikml float64 FK at the flange: < 1 mm (poses: and < 0.01 rad), "
                         "inside the limits (1e-6 rad slack); TRAC-IK on the iiwa7 given the "
                         "full pose"}  # fmt: skip
    write_result(args.out, {"meta": meta, "rows": rows, "curobo_protocol": proto,
                            "targets": checks, "skipped": skipped})  # fmt: skip
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
