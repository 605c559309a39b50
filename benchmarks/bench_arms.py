"""Full-pose IK on real arms: ikml (random seeds, learned seeds) vs roboticstoolbox, TRAC-IK, pk.

One run per arm (panda, ur5, xarm7 from example-robot-data's URDFs, and the paper's iiwa7), the
same reachable pose targets for every solver (flange poses of joint vectors uniform within the
limits), quiet and then again with a background process burning one core. Success is re-checked
here with ikml's float64 FK for every solver: position error < 1 mm and rotation error < 0.01 rad,
inside the joint limits.

- ikml lm: the compiled LM kernel on the whole batch, random seeds (with restarts, and single shot);
- ikml knn_pose_lm / ffnn_pose_lm: the learned-seed hybrids (checkpoints under ``--ckpt-root``;
  ``--train`` fits them first on ``--train-data``), with restarts and single shot;
- rtb ``ik_LM`` (C++): its own Panda model; the other arms through rtb's URDF loader on the same
  URDF (meshes stripped, it cannot resolve them offline), the iiwa7 from its DH table;
- TRAC-IK (``pytracik``) on the same URDF (the iiwa7: its DH table written as a URDF);
- pytorch-kinematics ``PseudoInverseIK``, batched, 10 retries.

rtb and TRAC-IK have no batch call: their throughput is their per-target loop over ``--n-anchor``
targets (each starts from the same random seed as the others' first seed).

    pip install -e '.[robots,bench]'
    python benchmarks/bench_arms.py --ckpt-root /tmp/ikb --train              # ~15 min on 2 cores
    python benchmarks/bench_arms.py --arms panda --batch 10000 --no-hog --ckpt-root /tmp/ikb

``--suite erd`` (issue #25): every serial arm of example-robot-data 6.0.0 with >= 5 DOF between
a root and an end link (the table in ``benchmarks/erd_arms.py``: 68 chains of 45 URDFs; PR2 and
the TIAGos from ``base_link``, prismatic torso lift included; humanoids' and legged robots' arms
from the torso / base, left and right), each built by ``ikml.robot.from_package_urdf`` from its
root and end link alone. An arm that does not load is a row with the loader's message. On
``--n`` targets per arm (flange poses of joint vectors uniform in the limits: (B, 4, 4) poses
from 6 DOF, (B, 6) position + flange z direction on 5):

- ikml ``IK("lm", robot=robot)``, one target per call, and TRAC-IK (``pytracik``, one target per
  call, its defaults: 5 ms, 1e-5, Speed; it has no axis mode, so on a 5-DOF arm it is given the
  full pose, a harder target), timed in turns target by target (ikml, then TRAC-IK on the same
  target: drift cancels): p50 / p99 per target and their ratios ikml / TRAC-IK (< 1: ikml is
  faster), quiet and again with a process burning one core;
- ikml ``solve(targets, method="lm", robot=robot)`` on all of them at once: us per target;
- every success re-checked here from ``robot.fk_pose``: < 1 mm, < 0.01 rad (axis targets: the
  angle of the flange z to the target direction), inside the limits (TRAC-IK's continuous
  joints, unbounded there, first wrapped by 2 pi into them); "claims refuted" counts a solver's
  own successes that fail it;
- a kernel table: the compiled LM's time per iteration (``retries=[]``, ``max_iters``, one
  thread, ``--kernel-n`` targets, time over ``IKResult.iterations.sum()``) on TIAGo's and PR2's
  chains with the prismatic torso lift against the same chains with it made a revolute joint
  (limits [-1, 1] rad, the URDF text edited in memory).

    pip install -e '.[robots,bench]'
    python benchmarks/bench_arms.py --suite erd                         # all 68 chains, 1000 each
    python benchmarks/bench_arms.py --suite erd --arms panda,tiago,pr2,so100 --n 200  # a smoke run

It prints the arm table (URDF, root, end, DOF, joints, kind, load status), the figures and the
kernel table, and writes ``outputs/benchmarks/bench_arms_erd.json``.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import platform
import tempfile
import time
import xml.etree.ElementTree as ET
import zlib
from pathlib import Path

import numpy as np
import torch
from _common import core_hog, write_result

import ikml
from ikml.problem import IKProblem
from ikml.solvers import LevenbergMarquardt

POS_TOL_MM = 1.0
ROT_TOL_RAD = 0.01
ROT_TOL_DEG = math.degrees(ROT_TOL_RAD) * (1 - 1e-9)  # ikml's threshold is strict: < 0.01 rad
HYBRIDS = ("knn_pose_lm", "ffnn_pose_lm")


# --------------------------------------------------------------------------- scoring
def _check(robot, q: np.ndarray, poses: torch.Tensor) -> dict:
    """Success re-checked by ikml's FK: < 1 mm and < 0.01 rad, inside the limits."""
    q_t = torch.as_tensor(np.asarray(q, dtype=np.float64))
    err_m, rot = IKProblem(robot, poses).errors(q_t)
    # 1e-6 rad of slack: TRAC-IK keeps its limits in float32
    inside = robot.within_limits(q_t, tol_rad=1e-6)
    ok = (err_m * 1000 < POS_TOL_MM) & (rot < ROT_TOL_RAD) & inside
    return {
        "success_rate": float(ok.double().mean()),
        "err_mm_p50": float(err_m.median() * 1000),
        "rot_err_deg_p50": float(torch.rad2deg(rot).median()),
        "limit_violations": int((~inside).sum()),
    }


def _row(arm, solver, load, check, time_s, iters, n, batch) -> dict:
    return {
        "arm": arm,
        "solver": solver,
        "load": load,
        "n": n,
        "batch": batch,
        **check,
        "mean_iterations": float(np.mean(iters)) if len(iters) else math.nan,
        "time_s": float(time_s),
        "us_per_target": float(time_s / n * 1e6),
        "solves_per_s": float(n / time_s),
    }


# --------------------------------------------------------------------------- ikml
def ikml_batch(solver, robot, poses, seed: int = 1):
    """One call on the whole batch (after a warm-up call on 64 targets)."""
    solver.solve(IKProblem(robot, poses[:64], rot_tol_deg=ROT_TOL_DEG),
                 generator=torch.Generator().manual_seed(0))  # fmt: skip
    start = time.perf_counter()
    res = solver.solve(
        IKProblem(robot, poses, rot_tol_deg=ROT_TOL_DEG),
        generator=torch.Generator().manual_seed(seed),
    )
    elapsed = time.perf_counter() - start
    return res.q.double().numpy(), res.iterations.numpy(), elapsed


def train_pose_models(arm: str, models: list[str], data: str, root: Path) -> None:
    """Fit the pose predictors of ``arm`` on ``data`` into ``root/checkpoints`` (the stages'
    own train function; the dataset is generated when missing)."""
    from hydra import compose, initialize_config_dir
    from omegaconf import open_dict

    from ikml.registry import conf_dir
    from ikml.train import train

    for model in models:
        with initialize_config_dir(str(conf_dir()), version_base="1.3"):
            cfg = compose(
                "train",
                overrides=[f"robot={arm}", f"data={data}", f"model={model}", "logger=none",
                           "callbacks=none", "n_fitness_targets=20000",
                           "trainer.enable_progress_bar=false"],
            )  # fmt: skip
        with open_dict(cfg):
            cfg.paths.root_dir = str(root)
            cfg.paths.output_dir = str(root / "outputs" / "train" / f"{arm}-{model}")
        start = time.perf_counter()
        metrics = train(cfg)
        print(
            f"  trained {arm}/{model} on data={data} in {time.perf_counter() - start:.0f} s: "
            f"one-shot {metrics['fitness_mm_p50']:.1f} mm, {metrics['rot_fitness_deg_p50']:.1f} "
            "deg (p50)",
            flush=True,
        )


# --------------------------------------------------------------------------- anchors
_NOT_KINEMATICS = ("visual", "collision", "inertial", "transmission", "gazebo", "ros2_control",
                   "safety_controller")  # fmt: skip


def _kinematic_urdf(text: str) -> str:
    """The URDF without meshes, inertias, transmissions, plugins and soft limits: what
    kinematics needs, and what the anchors' parsers load without resolving ``package://``
    paths. (pytracik reads a ``<safety_controller>``'s soft limits as 0: the Panda's would
    become [0, 0]; its hard ``<limit>`` bounds are the same numbers.)"""
    root = ET.fromstring(text.encode())
    for parent in root.iter():
        for child in list(parent):
            if child.tag in _NOT_KINEMATICS:
                parent.remove(child)
    return ET.tostring(root, encoding="unicode")


def _urdf_of(robot) -> tuple[str, str, str]:
    """(URDF text, base link, tip link) of the robot, for the anchors."""
    src = robot.source
    if src.get("kind") == "dh":
        from bench_ik import _iiwa_urdf

        return _iiwa_urdf(robot), "base", "flange"
    root = src.get("root_link") or robot.chain._root.name
    return _kinematic_urdf(Path(src["path"]).read_text()), root, src["end_link"]


def _rtb_ets(robot):
    import roboticstoolbox as rtb

    src = robot.source
    if src.get("kind") == "dh":
        from bench_ik import _dh_rows

        links = [
            rtb.RevoluteDH(d=d / 1000, a=a / 1000, alpha=math.radians(al), qlim=np.deg2rad(lim))
            for d, a, al, lim in _dh_rows(robot)
        ]
        return rtb.DHRobot(links).ets(), "DH table"
    if src.get("urdf", "").startswith("panda_description"):
        return rtb.models.Panda().ets(end=src["end_link"]), "rtb's Panda model"
    text, base, tip = _urdf_of(robot)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "arm.urdf"
        path.write_text(text)
        model = rtb.Robot.URDF(str(path))
    return model.ets(start=base, end=tip), "the same URDF"


def rtb_single(robot, poses, seeds):
    ets, what = _rtb_ets(robot)
    mats, s_np = poses.numpy(), seeds.numpy()
    # its own check on the same FK first: a different model would show up here, not as IK
    ref = np.stack([ets.fkine(s).A for s in s_np[:8]])
    dev = float(np.abs(ref - robot.fk_pose(seeds[:8]).numpy()).max())
    if dev > 1e-9:
        raise ValueError(f"rtb's model of {robot.name} differs from ikml's by {dev:.2e}")
    for i in range(5):
        ets.ik_LM(mats[i], q0=s_np[i])
    qs, its = [], []
    start = time.perf_counter()
    for i in range(mats.shape[0]):
        sol = ets.ik_LM(mats[i], q0=s_np[i])
        qs.append(sol.q)
        its.append(sol.iterations)
    return np.stack(qs), np.asarray(its), time.perf_counter() - start, what


def tracik_single(robot, poses, seeds):
    import pytracik
    from scipy.spatial.transform import Rotation

    text, base, tip = _urdf_of(robot)
    # its defaults: 5 ms timeout, epsilon 1e-5, Speed (the first solution found)
    solver = pytracik.TRAC_IK(base, tip, text, 0.005, 1e-5, pytracik.SolveType.Speed)
    mats = poses.numpy()
    quat = Rotation.from_matrix(mats[:, :3, :3]).as_quat()  # x, y, z, w
    s_np = seeds.numpy()
    qs = []
    start = time.perf_counter()
    for i in range(mats.shape[0]):
        x, y, z = mats[i, :3, 3]
        out = pytracik.ik(solver, s_np[i], x, y, z, *quat[i])
        qs.append(np.asarray(out, dtype=np.float64)[1:])  # [status, q...]
    return np.stack(qs), np.zeros(0), time.perf_counter() - start


def pk_batch(robot, poses, retries: int = 10):
    import pytorch_kinematics as pk

    ik = pk.PseudoInverseIK(
        robot.chain,
        num_retries=retries,
        joint_limits=robot.limits,
        pos_tolerance=POS_TOL_MM / 1000,
        rot_tolerance=ROT_TOL_RAD,
        max_iterations=50,
    )

    def solve(t):
        sol = ik.solve(pk.Transform3d(matrix=t, dtype=torch.float64))
        err = sol.err_pos + sol.err_rot  # (N, retries)
        err[~robot.within_limits(sol.solutions)] = math.inf
        best = err.argmin(dim=1)
        return sol.solutions[torch.arange(t.shape[0]), best], sol.iterations

    solve(poses[:8])
    start = time.perf_counter()
    q, it = solve(poses)
    return q.numpy(), np.full(poses.shape[0], it), time.perf_counter() - start


# --------------------------------------------------------------------------- the run
def measure(args, arm: str, load: str) -> list[dict]:
    robot = ikml.load_robot(arm)
    gen = torch.Generator().manual_seed(args.seed)
    q_true = robot.sample_q(args.batch, gen)
    poses = robot.fk_pose(q_true)
    seeds = robot.sample_q(args.batch, gen)  # the anchors' first seed
    rows: list[dict] = []

    def add(name, q, iters, time_s, n, batch, **extra):
        row = _row(arm, name, load, _check(robot, q, poses[:n]), time_s, iters, n, batch)
        row.update(extra)
        rows.append(row)
        print(
            f"  [{arm} {load}] {name:30s} n={n:<6d} success={row['success_rate']:.4f} "
            f"iters={row['mean_iterations']:6.2f} {row['us_per_target']:9.1f} us/target "
            f"{row['solves_per_s']:9.0f}/s",
            flush=True,
        )

    b = args.batch
    env_threads = os.environ.get("IKML_NUM_THREADS")
    for threads in args.thread_counts:
        # the kernel, the k-NN search and torch's own ops all on that many threads
        os.environ["IKML_NUM_THREADS"] = str(threads)
        with ikml.kernels.torch_threads(threads):
            for retries, tag in (([4, 16, 64], ""), ([], " single-shot")):
                lm = LevenbergMarquardt(backend="kernel", threads=threads, retries=retries)
                add(f"ikml lm{tag} thr={threads}", *ikml_batch(lm, robot, poses), b, True)
            for hybrid in HYBRIDS:
                for retries, tag in (([4, 16, 64], ""), ([], " single-shot")):
                    try:
                        options = {"stages.1.retries": retries, "stages.1.threads": threads}
                        solver = ikml.get_solver(hybrid, robot=arm, **options)
                        out = ikml_batch(solver, robot, poses)
                    except ValueError as exc:  # no checkpoint for this arm
                        print(f"  skip {hybrid} on {arm}: {str(exc)[:120]}")
                        break
                    add(f"ikml {hybrid}{tag} thr={threads}", *out, b, True)
    if env_threads is None:
        os.environ.pop("IKML_NUM_THREADS", None)
    else:
        os.environ["IKML_NUM_THREADS"] = env_threads
    n = min(args.n_anchor, b)
    if not args.skip_rtb:
        try:
            q, its, t, what = rtb_single(robot, poses[:n], seeds[:n])
            add("rtb ik_LM (C++)", q, its, t, n, False, model=what)
        except ImportError:
            print("  roboticstoolbox-python not installed: pip install -e '.[bench]'")
    if not args.skip_tracik:
        try:
            add("TRAC-IK", *tracik_single(robot, poses[:n], seeds[:n]), n, False)
        except ImportError:
            print("  pytracik not installed: pip install -e '.[bench]'")
    if not args.skip_pk:
        n_pk = min(args.n_pk, b)
        add("pk PseudoInverseIK", *pk_batch(robot, poses[:n_pk]), n_pk, True)
    return rows


def _ratios(rows: list[dict]) -> None:
    """Per row: throughput over TRAC-IK and rtb of the same arm and load; hybrids: iterations
    of random-seed lm over theirs (same mode and threads); the slowdown under the core hog."""
    by = {(r["arm"], r["load"], r["solver"]): r for r in rows}
    for r in rows:
        for anchor, key in (("TRAC-IK", "x_tracik"), ("rtb ik_LM (C++)", "x_rtb")):
            ref = by.get((r["arm"], r["load"], anchor))
            if ref:
                r[key] = r["solves_per_s"] / ref["solves_per_s"]
        for hybrid in HYBRIDS:
            if r["solver"].startswith(f"ikml {hybrid}"):
                base = by.get((r["arm"], r["load"], r["solver"].replace(hybrid, "lm")))
                if base:
                    r["iterations_vs_lm"] = base["mean_iterations"] / r["mean_iterations"]
                    r["time_vs_lm"] = base["time_s"] / r["time_s"]
        quiet = by.get((r["arm"], "quiet", r["solver"]))
        if r["load"] == "hog" and quiet:
            r["hog_slowdown"] = quiet["solves_per_s"] / r["solves_per_s"]


# --------------------------------------------------------------------------- the erd suite
ERD_PACKAGE = "example-robot-data"
#: TRAC-IK keeps its limits in float32: this much slack on the limit check [rad | m]
LIMIT_SLACK = 1e-6


class _Captured(logging.Handler):
    """The warnings the loader logs while one arm loads (a gripper-looking joint, ...)."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


def _one_line(exc: BaseException, limit: int = 400) -> str:
    text = " ".join(f"{type(exc).__name__}: {exc}".split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _joint_code(robot) -> str:
    """'prrrrcrc': one letter per variable (prismatic, revolute, continuous)."""
    return "".join(
        "p" if p else "c" if c else "r" for p, c in zip(robot.is_prismatic, robot.is_continuous)
    )


def _tracik_solver(robot):
    import pytracik

    text, base, tip = _urdf_of(robot)
    # its defaults, as `tracik_single`: 5 ms timeout, epsilon 1e-5, Speed
    solver = pytracik.TRAC_IK(base, tip, text, 0.005, 1e-5, pytracik.SolveType.Speed)
    n = int(pytracik.get_num_joints(solver))
    if n != robot.dof:
        raise ValueError(f"TRAC-IK's chain {base} -> {tip} has {n} joints, ikml's {robot.dof}")
    # its own FK against ikml's on the same joint vectors: another model would show up here
    q = robot.sample_q(8, torch.Generator().manual_seed(1))
    ref = robot.fk_pose(q).numpy()
    fk = np.stack([np.asarray(pytracik.fk(solver, qi), dtype=np.float64) for qi in q.numpy()])
    return solver, float(np.abs(fk - ref).max())


def load_erd_arm(arm) -> dict:
    """One row of the arm table: the robot from its root and end link alone (or the loader's
    message), its kind of target and its TRAC-IK (or why not)."""
    row = {"arm": arm.name, "urdf": arm.urdf, "root": arm.root, "end": arm.end,
           "expected_dof": arm.dof, "group": arm.group}  # fmt: skip
    captured = _Captured()
    logger = logging.getLogger("ikml")
    logger.addHandler(captured)
    start = time.perf_counter()
    try:
        robot = ikml.robot.from_package_urdf(ERD_PACKAGE, arm.urdf, arm.end, root_link=arm.root)
        robot.fk_pose(robot.sample_q(2, torch.Generator().manual_seed(0)))  # it computes
    except Exception as exc:  # any failure of the loader is this row's finding
        row.update(status="load error", error=_one_line(exc), warnings=captured.messages)
        return row
    finally:
        logger.removeHandler(captured)
        row["load_s"] = time.perf_counter() - start
    row.update(
        status="ok", error=None, warnings=captured.messages, robot_name=robot.name,
        dof=robot.dof, joints=_joint_code(robot), kind=_kind(robot.dof),
        limits=robot.limits.tolist(),
    )  # fmt: skip
    if robot.dof < 5:
        row.update(status="skipped", error=f"{robot.dof} DOF (< 5)")
    row["_robot"] = robot
    try:
        row["_tracik"], row["tracik_fk_dev_m"] = _tracik_solver(robot)
        row["tracik_error"] = None
    except ImportError:
        row["tracik_error"] = "pytracik not installed: pip install -e '.[bench]'"
    except Exception as exc:
        row["tracik_error"] = _one_line(exc)
    return row


def _kind(dof: int) -> str:
    """The targets that fit an arm: full poses from 6 DOF, position + flange z on 5."""
    return "pose" if dof >= 6 else "axis"


def _arm_seed(name: str, seed: int) -> int:
    return (zlib.crc32(name.encode()) + 1_000_003 * seed) % 2**31


def erd_targets(robot, kind: str, n: int, seed: int):
    """(poses (n, 4, 4), targets: the poses or (n, 6) position + flange z, TRAC-IK seeds)."""
    gen = torch.Generator().manual_seed(seed)
    poses = robot.fk_pose(robot.sample_q(n, gen))
    seeds = robot.sample_q(n, gen)
    if kind == "axis":
        targets = torch.cat([poses[:, :3, 3], poses[:, :3, 2]], dim=1)
    else:
        targets = poses
    return poses.numpy(), np.ascontiguousarray(targets.numpy()), seeds.numpy()


def erd_check(robot, q: np.ndarray, poses: np.ndarray, kind: str) -> dict[str, np.ndarray]:
    """Each solution re-checked from ``robot.fk_pose``: position error [mm], rotation error [rad]
    (axis: the angle of the flange z to the target's), inside the limits, and ``ok``."""
    q_t = torch.as_tensor(np.asarray(q, dtype=np.float64))
    finite = torch.isfinite(q_t).all(dim=1)
    fk = robot.fk_pose(torch.where(finite[:, None], q_t, 0.0)).numpy()
    err_mm = np.linalg.norm(fk[:, :3, 3] - poses[:, :3, 3], axis=1) * 1000
    if kind == "axis":
        a, b = fk[:, :3, 2], poses[:, :3, 2]
        rot = np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.einsum("ij,ij->i", a, b))
    else:
        r = np.einsum("nji,njk->nik", fk[:, :3, :3], poses[:, :3, :3])  # R_fk^T R_target
        vee = np.stack([r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0], r[:, 1, 0] - r[:, 0, 1]])
        rot = np.arctan2(np.linalg.norm(vee, axis=0) / 2, (np.trace(r, axis1=1, axis2=2) - 1) / 2)
    inside = robot.within_limits(q_t, tol_rad=LIMIT_SLACK).numpy() & finite.numpy()
    ok = (err_mm < POS_TOL_MM) & (rot < ROT_TOL_RAD) & inside
    return {"err_mm": err_mm, "rot_rad": rot, "inside": inside, "ok": ok}


def _wrap_continuous(robot, q: np.ndarray) -> tuple[np.ndarray, int]:
    """TRAC-IK's continuous joints are unbounded: each by 2 pi into the robot's limits (the
    same physical pose); how many solutions that moved."""
    cont = robot.is_continuous
    if not cont.any():
        return q, 0
    lo, hi = robot.limits[:, 0].numpy()[cont], robot.limits[:, 1].numpy()[cont]
    q = q.copy()
    qc = q[:, cont]
    outside = (qc < lo - LIMIT_SLACK) | (qc > hi + LIMIT_SLACK)
    q[:, cont] = np.where(outside, lo + np.remainder(qc - lo, 2 * math.pi), qc)
    return q, int(outside.any(axis=1).sum())


def _pct(x: np.ndarray, p: float) -> float:
    return float(np.percentile(x, p)) if len(x) else math.nan


def _scored(prefix: str, check: dict, claimed: np.ndarray) -> dict:
    ok = check["ok"]
    return {
        f"{prefix}_success": float(ok.mean()),
        f"{prefix}_claimed": float(np.mean(claimed)),
        f"{prefix}_claims_refuted": int((claimed & ~ok).sum()),
        f"{prefix}_limit_violations": int((~check["inside"]).sum()),
        f"{prefix}_err_mm_p50": float(np.median(check["err_mm"])),
    }


def erd_turns(entry: dict, args, load: str) -> dict:
    """ikml ``IK`` and TRAC-IK, one target per call, in turns on each target; the batched
    ``solve`` on all of them."""
    import pytracik
    from scipy.spatial.transform import Rotation

    robot, kind = entry["_robot"], entry["kind"]
    poses, targets, seeds = erd_targets(robot, kind, args.n, _arm_seed(entry["arm"], args.seed))
    n = len(poses)
    ik = ikml.IK("lm", robot=robot)
    singles = [np.ascontiguousarray(targets[i : i + 1]) for i in range(n)]
    tracik = entry.get("_tracik")
    quat = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # x, y, z, w
    anchor_args = [(seeds[i], *poses[i, :3, 3].tolist(), *quat[i].tolist()) for i in range(n)]
    for i in range(min(n, 5)):  # warm-up: the kernels compile on a first call
        ik(singles[i], seed=i)
        if tracik is not None:
            pytracik.ik(tracik, *anchor_args[i])
    q_ik = np.zeros((n, robot.dof))
    claimed_ik = np.zeros(n, dtype=bool)
    iters = np.zeros(n)
    q_tr = np.full((n, robot.dof), np.nan)
    status = np.full(n, -99.0)
    t_ik = np.zeros(n)
    t_tr = np.full(n, np.nan)
    clock = time.perf_counter_ns
    for i in range(n):
        t0 = clock()
        out = ik(singles[i], seed=i)
        t1 = clock()
        t_ik[i] = (t1 - t0) / 1000
        q_ik[i], claimed_ik[i], iters[i] = out.q[0], out.success[0], out.iterations[0]
        if tracik is not None:
            t1 = clock()
            sol = pytracik.ik(tracik, *anchor_args[i])
            t_tr[i] = (clock() - t1) / 1000
            status[i], q_tr[i] = sol[0], sol[1:]
    row = {"arm": entry["arm"], "load": load, "n": n, "kind": kind, "dof": robot.dof}
    row.update(_scored("ikml", erd_check(robot, q_ik, poses, kind), claimed_ik))
    row.update(ikml_mean_iterations=float(iters.mean()), ikml_p50_us=_pct(t_ik, 50),
               ikml_p99_us=_pct(t_ik, 99), ikml_mean_us=float(t_ik.mean()))  # fmt: skip
    if tracik is not None:
        q_tr, wrapped = _wrap_continuous(robot, q_tr)
        row.update(_scored("tracik", erd_check(robot, q_tr, poses, kind), status > 0))
        row.update(
            tracik_target="full pose" if kind == "axis" else "pose",
            tracik_wrapped=wrapped, tracik_p50_us=_pct(t_tr, 50), tracik_p99_us=_pct(t_tr, 99),
            tracik_mean_us=float(t_tr.mean()),
        )  # fmt: skip
        row["ratio_p50"] = row["ikml_p50_us"] / row["tracik_p50_us"]
        row["ratio_p99"] = row["ikml_p99_us"] / row["tracik_p99_us"]
        row["paired_ratio_p50"] = float(np.median(t_ik / t_tr))  # per target, then the median
    # the batch: one call on all targets
    opts = {} if args.threads is None else {"threads": args.threads}
    # warm-up on the same batch, another seed: a first call of a batch size builds buffers
    ikml.solve(targets, method="lm", robot=robot, seed=1, **opts)
    start = time.perf_counter()
    res = ikml.solve(targets, method="lm", robot=robot, **opts)
    elapsed = time.perf_counter() - start
    check = erd_check(robot, res.q.double().numpy(), poses, kind)
    row.update(_scored("batch", check, res.success.numpy().astype(bool)))
    row.update(batch_us_per_target=elapsed / n * 1e6,
               batch_mean_iterations=float(res.iterations.double().mean()))  # fmt: skip
    return row


# --------------------------------------------------------------------------- kernel: prismatic
def _revolute_twin_text(text: str, joint: str, lower: float = -1.0, upper: float = 1.0) -> str:
    """The URDF text with ``joint`` made a revolute joint with limits [lower, upper] rad."""
    root = ET.fromstring(text.encode())
    found = [j for j in root.findall("joint") if j.get("name") == joint]
    if not found:
        raise ValueError(f"no joint {joint!r} in the URDF")
    el = found[0]
    el.set("type", "revolute")
    limit = el.find("limit")
    if limit is None:
        limit = ET.SubElement(el, "limit", effort="1", velocity="1")
    limit.set("lower", str(lower))
    limit.set("upper", str(upper))
    for soft in el.findall("safety_controller"):  # its soft limits are metres
        el.remove(soft)
    return ET.tostring(root, encoding="unicode")


def _per_iteration(robot, targets: torch.Tensor, max_iters: int, threads: int | None) -> dict:
    opts = {} if threads is None else {"threads": threads}
    start = time.perf_counter()
    res = ikml.solve(targets, method="lm", robot=robot, retries=[], max_iters=max_iters, **opts)
    elapsed = time.perf_counter() - start
    total = int(res.iterations.sum())
    return {"time_s": elapsed, "iterations": total, "ns_per_iteration": elapsed / total * 1e9,
            "success": float(res.success.double().mean())}  # fmt: skip


def kernel_prismatic(args, arm, joint: str = "torso_lift_joint") -> dict:
    """The compiled LM's time per iteration on ``arm`` (a prismatic joint in its chain) and on
    its revolute twin, alternated ``--kernel-reps`` times; the median of each."""
    robot = ikml.robot.from_package_urdf(ERD_PACKAGE, arm.urdf, arm.end, root_link=arm.root)
    text = Path(robot.source["path"]).read_text()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"{arm.name}_revolute.urdf"
        path.write_text(_revolute_twin_text(text, joint))
        twin = ikml.robot.from_urdf(path, arm.end, arm.root, name=f"{robot.name}-revolute")
    if twin.is_prismatic.any() or twin.dof != robot.dof:
        raise ValueError(f"the twin of {arm.name} is not all-revolute: {_joint_code(twin)}")
    gen = torch.Generator().manual_seed(args.seed)
    pairs = {}
    for tag, r in (("prismatic", robot), ("revolute", twin)):
        targets = r.fk_pose(r.sample_q(args.kernel_n, gen))
        _per_iteration(r, targets[:256], args.kernel_iters, args.threads)  # warm-up
        pairs[tag] = (r, targets, [])
    for _ in range(args.kernel_reps):
        for _tag, (r, targets, runs) in pairs.items():
            runs.append(_per_iteration(r, targets, args.kernel_iters, args.threads))
    row = {"arm": arm.name, "joint": joint, "n": args.kernel_n, "max_iters": args.kernel_iters,
           "threads": args.threads, "reps": args.kernel_reps}  # fmt: skip
    r_n = args.kernel_n
    for tag, (r, _targets, runs) in pairs.items():
        row[f"{tag}_joints"] = _joint_code(r)
        row[f"{tag}_ns_per_iteration"] = float(np.median([x["ns_per_iteration"] for x in runs]))
        row[f"{tag}_mean_iterations"] = float(np.mean([x["iterations"] for x in runs]) / r_n)
        row[f"{tag}_success"] = float(np.mean([x["success"] for x in runs]))
        row[f"{tag}_runs"] = runs
    row["ratio"] = row["prismatic_ns_per_iteration"] / row["revolute_ns_per_iteration"]
    return row


# --------------------------------------------------------------------------- erd: the run
def _pick_arms(spec: str | None):
    from erd_arms import ARMS

    if not spec:
        return list(ARMS)
    tokens = [t.strip() for t in spec.split(",") if t.strip()]
    names = {a.name for a in ARMS}
    # a token that names an arm is that arm ("tiago"); any other a prefix ("talos", "pr2")
    picked = [
        a for a in ARMS
        if any(a.name == t or (t not in names and a.name.startswith(t)) for t in tokens)
    ]  # fmt: skip
    unknown = [t for t in tokens if not any(a.name == t or a.name.startswith(t) for a in ARMS)]
    if unknown:
        raise SystemExit(f"--arms: no erd arm named or starting with {unknown}; "
                         f"known: {[a.name for a in ARMS]}")  # fmt: skip
    return picked


def _fmt(x, spec: str, width: int) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return f"{'-':>{width}s}"
    return f"{x:>{width}{spec}}"


def _print_arm_table(entries: list[dict]) -> None:
    head = (f"{'arm':32s} {'URDF':52s} {'root':20s} {'end':24s} {'dof':>3s} {'joints':9s} "
            f"{'kind':5s} status")  # fmt: skip
    print("\n" + head + "\n" + "-" * len(head))
    for e in entries:
        status = e["status"]
        if e["status"] != "ok":
            status += f": {e['error']}"
        elif e.get("tracik_error"):
            status += f" (TRAC-IK: {e['tracik_error']})"
        elif e.get("tracik_fk_dev_m", 0) > 1e-6:
            status += f" (TRAC-IK's FK differs by {e['tracik_fk_dev_m']:.1e} m)"
        if e.get("dof", e["expected_dof"]) != e["expected_dof"]:
            status += f" (expected {e['expected_dof']} DOF)"
        if e.get("warnings"):
            status += f" [{len(e['warnings'])} loader warning(s)]"
        print(f"{e['arm']:32s} {e['urdf']:52s} {e['root']:20s} {e['end']:24s} "
              f"{e.get('dof', e['expected_dof']):>3d} {e.get('joints', '-'):9s} "
              f"{e.get('kind', _kind(e['expected_dof'])):5s} {status}")  # fmt: skip


def _print_figures(rows: list[dict]) -> None:
    head = (
        f"{'arm':32s} {'kind':5s} {'load':5s} {'n':>5s} | {'ikml ok':>7s} {'p50 us':>7s} "
        f"{'p99 us':>7s} {'iters':>5s} | {'batch ok':>8s} {'us/tgt':>7s} | {'TRAC ok':>7s} "
        f"{'p50 us':>7s} {'p99 us':>7s} | {'p50 x':>6s} {'p99 x':>6s}  note"
    )
    print("\n" + head + "\n" + "-" * len(head))
    for r in rows:
        if "error" in r:
            print(f"{r['arm']:32s} {'':5s} {r['load']:5s} measure error: {r['error']}")
            continue
        note = []
        if r.get("tracik_target") == "full pose":
            note.append("TRAC-IK on the full pose (no axis mode)")
        if r.get("tracik_wrapped"):
            note.append(f"{r['tracik_wrapped']} TRAC-IK answers wrapped by 2pi")
        refuted = {k: r.get(f"{k}_claims_refuted", 0) for k in ("ikml", "batch", "tracik")}
        if any(refuted.values()):
            note.append("claims refuted " + ", ".join(f"{k} {v}" for k, v in refuted.items() if v))
        print(
            f"{r['arm']:32s} {r['kind']:5s} {r['load']:5s} {r['n']:>5d} | "
            f"{r['ikml_success']:>7.3f} {r['ikml_p50_us']:>7.1f} {r['ikml_p99_us']:>7.1f} "
            f"{r['ikml_mean_iterations']:>5.1f} | {r['batch_success']:>8.3f} "
            f"{r['batch_us_per_target']:>7.1f} | {_fmt(r.get('tracik_success'), '.3f', 7)} "
            f"{_fmt(r.get('tracik_p50_us'), '.1f', 7)} {_fmt(r.get('tracik_p99_us'), '.1f', 7)} | "
            f"{_fmt(r.get('ratio_p50'), '.3f', 6)} {_fmt(r.get('ratio_p99'), '.3f', 6)}  "
            f"{'; '.join(note)}"
        )


def erd_main(args) -> None:
    arms = _pick_arms(args.arms)
    load_start = os.getloadavg()
    print(f"erd suite: {len(arms)} chains of {ERD_PACKAGE}, {args.n} targets each", flush=True)
    entries = []
    for arm in arms:
        entry = load_erd_arm(arm)
        if args.skip_tracik and "_tracik" in entry:
            entry.pop("_tracik")
            entry["tracik_error"] = "skipped (--skip-tracik)"
        entries.append(entry)
        print(f"  {arm.name:32s} {entry['status']}"
              + (f": {entry['error']}" if entry["error"] else ""), flush=True)  # fmt: skip
    _print_arm_table(entries)
    rows: list[dict] = []
    loads = ["quiet"] if args.no_hog else ["quiet", "hog"]
    for load in loads:
        with core_hog(load == "hog"):
            for entry in entries:
                if entry["status"] != "ok":
                    continue
                try:
                    row = erd_turns(entry, args, load)
                except Exception as exc:  # a solver that throws on an arm is a finding too
                    row = {"arm": entry["arm"], "load": load, "error": _one_line(exc)}
                rows.append(row)
                if "error" in row:
                    print(f"  [{load}] {entry['arm']}: measure error: {row['error']}", flush=True)
                else:
                    print(
                        f"  [{load}] {entry['arm']:32s} ikml {row['ikml_success']:.3f} "
                        f"p50 {row['ikml_p50_us']:.1f} us | TRAC-IK "
                        f"{_fmt(row.get('tracik_success'), '.3f', 5)} p50 "
                        f"{_fmt(row.get('tracik_p50_us'), '.1f', 1)} us | batch "
                        f"{row['batch_us_per_target']:.1f} us/target",
                        flush=True,
                    )
    _print_figures(rows)

    kernel: list[dict] = []
    if not args.skip_kernel:
        from erd_arms import ARMS

        by_name = {a.name: a for a in ARMS}
        for name in args.kernel_arms.split(","):
            try:
                kernel.append(kernel_prismatic(args, by_name[name]))
            except Exception as exc:
                kernel.append({"arm": name, "error": _one_line(exc)})
        head = (
            f"{'arm':12s} {'prismatic':9s} {'ns/iter':>8s} {'iters':>6s} {'ok':>6s} | "
            f"{'revolute':9s} {'ns/iter':>8s} {'iters':>6s} {'ok':>6s} | {'ratio':>6s}"
        )
        print(f"\nkernel time per iteration: lm, retries=[], max_iters={args.kernel_iters}, "
              f"{args.kernel_n} pose targets, threads={args.threads}, median of "
              f"{args.kernel_reps} (prismatic / revolute)")  # fmt: skip
        print(head + "\n" + "-" * len(head))
        for k in kernel:
            if "error" in k:
                print(f"{k['arm']:12s} error: {k['error']}")
                continue
            print(
                f"{k['arm']:12s} {k['prismatic_joints']:9s} "
                f"{k['prismatic_ns_per_iteration']:>8.0f} "
                f"{k['prismatic_mean_iterations']:>6.2f} {k['prismatic_success']:>6.3f} | "
                f"{k['revolute_joints']:9s} {k['revolute_ns_per_iteration']:>8.0f} "
                f"{k['revolute_mean_iterations']:>6.2f} {k['revolute_success']:>6.3f} | "
                f"{k['ratio']:>6.3f}"
            )

    failed = [e for e in entries if e["status"] != "ok"]
    print(f"\n{len(entries) - len(failed)} of {len(entries)} chains loaded"
          + (":" if failed else ""))  # fmt: skip
    for e in failed:
        print(f"  {e['arm']} ({e['urdf']}, {e['root']} -> {e['end']}): {e['error']}")
    from importlib import metadata

    meta = {
        "suite": "erd",
        "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "torch": torch.__version__,
        "example_robot_data": metadata.version(ERD_PACKAGE),
        "pytracik": _version("pytracik"),
        "loadavg_start": load_start,
        "loadavg_end": os.getloadavg(),
        "seed": args.seed,
        "n": args.n,
        "threads": args.threads,
        "success": f"< {POS_TOL_MM} mm and < {ROT_TOL_RAD} rad (axis: flange z to the target "
        f"direction), within the limits (+{LIMIT_SLACK}), from robot.fk_pose",
        "note": "ratio_p50 / ratio_p99: ikml IK p50 / p99 over TRAC-IK's, timed in turns on the "
        "same targets (< 1: ikml faster); TRAC-IK on axis targets gets the full pose (it has no "
        "axis mode); claims_refuted: a solver's own successes that fail the re-check",
    }
    arm_rows = [{k: v for k, v in e.items() if not k.startswith("_")} for e in entries]
    out = Path(args.out or "outputs/benchmarks/bench_arms_erd.json")
    write_result(out, {"meta": meta, "arms": arm_rows, "rows": rows, "kernel": kernel})
    print(f"\nwrote {out}")


def _version(dist: str) -> str | None:
    from importlib import metadata

    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", choices=("arms", "erd"), default="arms",
                        help="arms: the per-arm comparison; erd: every example-robot-data "
                        "arm")  # fmt: skip
    parser.add_argument("--arms", default=None,
                        help="arms: config names (default panda,ur5,xarm7,iiwa7); erd: names or "
                        "prefixes from benchmarks/erd_arms.py (default all)")  # fmt: skip
    parser.add_argument("--batch", type=int, default=10_000, help="pose targets per arm")
    parser.add_argument("--n-anchor", type=int, default=1000, help="targets for rtb / TRAC-IK")
    parser.add_argument("--n-pk", type=int, default=1000, help="targets for pk")
    parser.add_argument("--threads", default="1,2", help="thread counts of the ikml runs")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-hog", action="store_true", help="skip the run with a core hog")
    parser.add_argument("--ckpt-root", default=None, help="IKML_ROOT with checkpoints/<arm>/")
    parser.add_argument("--train", action="store_true", help="fit the pose models first")
    parser.add_argument("--train-data", default="paper", help="data config of --train")
    parser.add_argument("--train-models", default="knn_pose", help="models of --train")
    parser.add_argument("--skip-rtb", action="store_true")
    parser.add_argument("--skip-tracik", action="store_true")
    parser.add_argument("--skip-pk", action="store_true")
    parser.add_argument("--out", default=None, help="default outputs/benchmarks/"
                        "bench_arms.json (erd: bench_arms_erd.json)")  # fmt: skip
    erd = parser.add_argument_group("--suite erd")
    erd.add_argument("--n", type=int, default=1000, help="targets per arm")
    erd.add_argument("--erd-threads", dest="erd_threads", type=int, default=1,
                     help="threads of the batched solve and the kernel table (0: ikml's "
                     "policy)")  # fmt: skip
    erd.add_argument("--skip-kernel", action="store_true", help="no prismatic-kernel table")
    erd.add_argument("--kernel-arms", default="tiago,pr2-left",
                     help="erd arms with a prismatic torso_lift_joint (the kernel "
                     "table)")  # fmt: skip
    erd.add_argument("--kernel-n", type=int, default=10_000, help="targets of the kernel table")
    erd.add_argument("--kernel-iters", type=int, default=20, help="max_iters of the kernel table")
    erd.add_argument("--kernel-reps", type=int, default=3, help="alternated runs, median taken")
    args = parser.parse_args()
    if args.suite == "erd":
        args.threads = args.erd_threads or None
        erd_main(args)
        return
    args.out = args.out or "outputs/benchmarks/bench_arms.json"
    args.thread_counts = [int(t) for t in args.threads.split(",")]
    arms = (args.arms or "panda,ur5,xarm7,iiwa7").split(",")
    if args.ckpt_root:
        os.environ["IKML_ROOT"] = args.ckpt_root
    if args.train:
        if not args.ckpt_root:
            parser.error("--train needs --ckpt-root (where the checkpoints go)")
        for arm in arms:
            train_pose_models(arm, args.train_models.split(","), args.train_data,
                              Path(args.ckpt_root))  # fmt: skip

    rows: list[dict] = []
    for arm in arms:
        rows += measure(args, arm, "quiet")
    if not args.no_hog:
        with core_hog(True):
            for arm in arms:
                rows += measure(args, arm, "hog")
    _ratios(rows)

    head = (
        f"{'arm':6s} {'solver':32s} {'load':5s} {'n':>6s} {'success':>8s} {'iters':>6s} "
        f"{'us/target':>10s} {'solves/s':>9s} {'x TRAC':>7s} {'x rtb':>7s} {'it x':>5s} "
        f"{'hog x':>6s}"
    )
    print("\n" + head + "\n" + "-" * len(head))
    for r in rows:
        print(
            f"{r['arm']:6s} {r['solver']:32s} {r['load']:5s} {r['n']:>6d} "
            f"{r['success_rate']:>8.4f} {r['mean_iterations']:>6.2f} {r['us_per_target']:>10.1f} "
            f"{r['solves_per_s']:>9.0f} {r.get('x_tracik', math.nan):>7.2f} "
            f"{r.get('x_rtb', math.nan):>7.2f} {r.get('iterations_vs_lm', math.nan):>5.2f} "
            f"{r.get('hog_slowdown', math.nan):>6.2f}"
        )
    meta = {
        "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "torch": torch.__version__,
        "seed": args.seed,
        "batch": args.batch,
        "success": f"< {POS_TOL_MM} mm and < {ROT_TOL_RAD} rad, within the limits",
        "note": "x TRAC / x rtb: throughput over that anchor on the same arm and load; it x: "
        "random-seed lm iterations over the hybrid's (same mode, threads)",
    }
    out = Path(args.out)
    write_result(out, {"meta": meta, "rows": rows})
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
