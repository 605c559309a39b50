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
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import torch
from _common import core_hog

import ikml
from ikml.files import write_json_atomic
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--arms", default="panda,ur5,xarm7,iiwa7")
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
    parser.add_argument("--out", default="outputs/benchmarks/bench_arms.json")
    args = parser.parse_args()
    args.thread_counts = [int(t) for t in args.threads.split(",")]
    arms = args.arms.split(",")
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
    write_json_atomic(out, {"meta": meta, "rows": rows})
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
