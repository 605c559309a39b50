"""Learned seeds that know about self-collision (issue 24, part 4): ffnn_pose on the Panda trained
with and without the refined loss's self-collision term, the share of its raw hypotheses that
self-collide, and what LM makes of them.

The same run twice (same data, seed and initial weights): ``model=ffnn_pose`` on the Panda to
``panda_hand_tcp`` (the flange ``panda_link8`` where that frame is missing), once as configured
(``self_collision_weight: 0``) and once with ``model.self_collision_weight=W`` and
``model.self_collision_margin_m=M``. On held-out targets (FK poses of q uniform in the limits,
never seen in training):

- the share of raw hypotheses that self-collide by ikml's sphere model (`ikml.collision`: the
  minimum signed distance over the self-collision pairs < 0), every head of every target,
  clamped into the limits as the solver receives them (and unclamped, as the net says them),
  beside IKFlow's published 5.42 % (``panda_full_tpm``, their own collision check: a rate of
  another checker, so a reference, not a like-for-like comparison) and beside the share of the
  targets' own joint vectors (the sphere model's base rate on uniform q);
- ``ffnn_pose_lm``'s success (< 1 mm and < 0.01 rad, within the limits), its iterations and
  the share of its answers that self-collide; and the same hybrid solved collision-aware
  (``self_collision=True``: an answer must be collision-free), beside ``lm`` from random seeds.

    pip install -e '.[robots]'
    python benchmarks/bench_collision_seeds.py --root /tmp/ikcs                 # a few minutes

Writes ``outputs/benchmarks/bench_collision_seeds.json`` (``--out``).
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
from _common import write_result

import ikml

TOL_MM = 1.0
ROT_TOL_DEG = math.degrees(0.01) * (1 - 1e-9)  # ikml's threshold is strict: < 0.01 rad
IKFLOW_PCT = 5.42  # IKFlow (Ames et al. 2022), panda_full_tpm: raw samples in self-collision
TCP = ["robot.end_link=panda_hand_tcp", "robot.name=panda_tcp"]


def _compose(overrides: list[str]):
    from hydra import compose, initialize_config_dir

    from ikml.registry import conf_dir

    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        return compose("train", overrides=overrides)


def _robot_overrides() -> tuple[list[str], object]:
    """The Panda to panda_hand_tcp, else its config's flange."""
    from omegaconf import OmegaConf

    for extra in (TCP, []):
        cfg = _compose(["robot=panda", *extra])
        try:
            return extra, ikml.load_robot(OmegaConf.to_container(cfg.robot, resolve=True))
        except ValueError as exc:
            print(f"  panda with {extra or 'its flange'}: {str(exc)[:120]}")
    raise SystemExit("no Panda: pip install -e '.[robots]'")


def train_variant(root: Path, robot_extra: list[str], args, weight: float) -> dict:
    """Fit ffnn_pose into ``root/checkpoints`` with the train stage's function."""
    import lightning as L
    from omegaconf import open_dict

    from ikml.train import train

    cfg = _compose(["robot=panda", *robot_extra, f"data={args.data}", "model=ffnn_pose",
                    f"model.max_epochs={args.epochs}", f"model.self_collision_weight={weight}",
                    f"model.self_collision_margin_m={args.margin}", "logger=none",
                    "callbacks=none", f"n_fitness_targets={args.fitness_targets}",
                    "trainer.enable_progress_bar=false", "trainer.enable_model_summary=false",
                    f"seed={args.seed}"])  # fmt: skip
    with open_dict(cfg):
        cfg.paths.root_dir = str(root)
        cfg.paths.output_dir = str(root / "outputs" / "train")
    L.seed_everything(args.seed, workers=True, verbose=False)  # what ikml.train's main does
    metrics = train(cfg)
    print(f"  trained weight={weight} in {metrics['train_time_s']:.0f} s", flush=True)
    return {k: v for k, v in metrics.items() if isinstance(v, int | float)}


def _share_pct(robot, q: torch.Tensor) -> float:
    from ikml.collision.pack import collision_model

    d = collision_model(robot).self_distances(robot, q.reshape(-1, robot.dof))
    return float((d < 0).double().mean()) * 100.0


def _solve_row(ik, targets: np.ndarray, robot) -> dict:
    ik(targets[:8])  # warm: compiled kernels, checkpoint
    start = time.perf_counter()
    out = ik(targets, seed=1)
    wall = time.perf_counter() - start
    row = {
        "success_rate": float(out.success.mean()),
        "mean_iterations": float(out.iterations.mean()),
        "answers_self_colliding_pct": _share_pct(robot, torch.from_numpy(out.q)),
        "us_per_target": wall / targets.shape[0] * 1e6,
    }
    if out.collision_free is not None:
        row["collision_free_rate"] = float(out.collision_free.mean())
    return row


def evaluate(root: Path | None, robot, poses: torch.Tensor, label: str) -> dict:
    """The raw heads' self-collision share and the hybrid's solves, the net under ``root``."""
    from ikml.models.base import load_predictor

    row: dict = {"variant": label}
    targets = poses.numpy()
    if root is not None:
        os.environ["IKML_ROOT"] = str(root)
        net = load_predictor(root / "checkpoints" / robot.name / "ffnn_pose", robot)
        heads = net.predict_many(poses, net.hypotheses)  # (B, M, n), unclamped
        row["hypotheses"] = net.hypotheses
        row["self_collision_weight"] = net.self_collision_weight
        row["self_collision_margin_m"] = net.self_collision_margin_m
        row["raw_self_colliding_pct"] = _share_pct(robot, robot.clamp(heads))
        row["raw_unclamped_self_colliding_pct"] = _share_pct(robot, heads)
        # per target: does any head / the head the solver ranks first collide
        from ikml.tables.table4 import best_head

        best = best_head(robot, heads, poses)
        row["best_head_self_colliding_pct"] = _share_pct(robot, robot.clamp(best))
        method = "ffnn_pose_lm"
    else:
        method = "lm"
    plain = ikml.IK(method, robot=robot, tol_mm=TOL_MM, rot_tol_deg=ROT_TOL_DEG)
    row["solve"] = _solve_row(plain, targets, robot)
    aware = ikml.IK(method, robot=robot, tol_mm=TOL_MM, rot_tol_deg=ROT_TOL_DEG,
                    self_collision=True)  # fmt: skip
    row["solve_self_collision"] = _solve_row(aware, targets, robot)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    where = "artefact root: <root>/{plain,self_collision}/checkpoints"
    parser.add_argument("--root", default="/tmp/ikml_collision_seeds", help=where)
    parser.add_argument("--data", default="small", help="conf/data (small: 58.6k train rows)")
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--weight", type=float, default=5.0, help="self_collision_weight")
    parser.add_argument("--margin", type=float, default=0.01, help="self_collision_margin_m")
    parser.add_argument("--targets", type=int, default=1000, help="held-out pose targets")
    parser.add_argument("--fitness-targets", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (shared CPU: 1)")
    parser.add_argument("--no-train", action="store_true", help="use the nets under --root")
    parser.add_argument("--out", default="outputs/benchmarks/bench_collision_seeds.json")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    robot_extra, robot = _robot_overrides()
    root = Path(args.root)
    variants = {"plain": 0.0, "self_collision": args.weight}
    train_metrics = {}
    if not args.no_train:
        for label, weight in variants.items():
            train_metrics[label] = train_variant(root / label, robot_extra, args, weight)

    q_t = robot.sample_q(args.targets, torch.Generator().manual_seed(10_000 + args.seed))
    poses = robot.fk_pose(q_t)
    rows = [evaluate(None, robot, poses, "lm (random seeds)")]
    for label in variants:
        row = evaluate(root / label, robot, poses, label)
        row["train"] = train_metrics.get(label)
        rows.append(row)

    from ikml.collision.pack import collision_model

    model = collision_model(robot)
    sphere_model = {"pairs": len(model.pairs), "spheres": model.n_spheres,
                    "pair_counts": model.info.get("pairs")}  # fmt: skip
    meta = {
        "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "torch": torch.__version__,
        "robot": robot.name,
        "end_link": robot_extra[0].split("=")[1] if robot_extra else "panda_link8",
        "data": args.data,
        "epochs": args.epochs,
        "seed": args.seed,
        "n_targets": args.targets,
        "targets": "FK poses of q uniform in the limits (held out: not the training grid)",
        "targets_own_q_self_colliding_pct": _share_pct(robot, q_t),
        "collision_model": sphere_model,
        "success": f"< {TOL_MM} mm and < 0.01 rad, within the limits",
        "ikflow_published_pct": IKFLOW_PCT,
        "ikflow_note": "IKFlow panda_full_tpm, raw samples in self-collision by its own checker",
        "note": "raw_self_colliding_pct: every head of every target, clamped into the limits, "
        "d_self < 0 by the sphere model; solve_self_collision: ikml.IK(..., self_collision=True)",
    }
    base = meta["targets_own_q_self_colliding_pct"]
    print(f"\nPanda ({meta['end_link']}), {args.targets} held-out pose targets; sphere model: "
          f"{meta['collision_model']['pairs']} pairs; the targets' own q self-collide "
          f"{base:.2f} %; IKFlow (panda_full_tpm, published): {IKFLOW_PCT} %")  # fmt: skip
    head = (f"{'variant':18s} {'raw %':>7s} {'best %':>7s} {'success':>8s} {'iters':>6s} "
            f"{'ans %':>6s} {'sc succ':>8s} {'sc iters':>8s} {'train s':>8s}")  # fmt: skip
    print(head + "\n" + "-" * len(head))
    for r in rows:
        t = (r.get("train") or {}).get("train_time_s", math.nan)
        print(f"{r['variant']:18s} {r.get('raw_self_colliding_pct', math.nan):>7.2f} "
              f"{r.get('best_head_self_colliding_pct', math.nan):>7.2f} "
              f"{r['solve']['success_rate']:>8.4f} {r['solve']['mean_iterations']:>6.2f} "
              f"{r['solve']['answers_self_colliding_pct']:>6.2f} "
              f"{r['solve_self_collision']['success_rate']:>8.4f} "
              f"{r['solve_self_collision']['mean_iterations']:>8.2f} {t:>8.0f}")  # fmt: skip
    out = Path(args.out)
    write_result(out, {"meta": meta, "rows": rows})
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
