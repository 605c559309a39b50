"""`python -m ikml.eval hybrid=<name>` or `solver=<name>`: the paper's protocol, Table 5.

The paper (section III.B.3): 100 random targets from the workspace sphere, the same for every
method, success = error < 1 mm. Per-target mode times each target alone, as the paper did;
``eval.batch=true`` solves all targets in one batched call and reports throughput. Sphere targets
that even a strong reference solve cannot reach are counted (``n_unreachable``): they fail for every
method alike.

``eval.targets=pose`` (or ``axis``) runs the same protocol on full flange poses (B, 4, 4) (or
position + tool-axis direction, (B, 6)) of joint vectors uniform within the limits; success then
also needs the rotation error below ``eval.rot_tol_deg``, and the rows carry rotation columns.
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from typing import Any

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from torch import Tensor
from tqdm.auto import tqdm

from ikml import cli
from ikml.config import build, get_float, get_int
from ikml.files import atomic_path, upsert_csv, write_json_atomic
from ikml.inputs import check_device
from ikml.method import pick_method
from ikml.problem import IKProblem
from ikml.registry import check_name, conf_dir
from ikml.robot import Robot
from ikml.solvers import LevenbergMarquardt, Solver
from ikml.tables.table5 import TABLE5_COLUMNS, convergence_curve, pad_histories, table5_row
from ikml.targets import TARGET_KINDS

__all__ = ["evaluate", "main", "sample_joint_paths", "validate"]

log = logging.getLogger(__name__)


def _device(name: object) -> torch.device:
    """``eval.device``: ``auto``, ``cpu``, ``cuda`` or ``cuda:<i>``."""
    return check_device(name, "eval.device")


def validate(cfg: DictConfig) -> None:
    """Every eval option this stage reads, checked before anything runs (ValueError names it)."""
    pick_method(cfg, "eval")
    check_name(OmegaConf.select(cfg, "robot.name"), "robot")
    get_int(cfg, "eval.n_targets", 1)
    get_int(cfg, "eval.seed", 0)
    get_int(cfg, "eval.solve_seed", 0)
    get_int(cfg, "eval.warmup", 0)
    get_float(cfg, "eval.tol_mm", positive=True)
    get_float(cfg, "eval.rot_tol_deg", positive=True)
    if cfg.eval.get("targets") not in TARGET_KINDS:
        raise ValueError(
            f"eval.targets must be one of {list(TARGET_KINDS)}, got {cfg.eval.get('targets')!r}"
        )
    for flag in ("batch", "reference_check"):
        if not isinstance(cfg.eval.get(flag), bool):
            raise ValueError(f"eval.{flag} must be true or false, got {cfg.eval.get(flag)!r}")
    _device(cfg.eval.device)
    label = cfg.eval.get("label")
    if label is not None:
        check_name(label, "eval.label")


def sample_joint_paths(
    robot: Robot,
    n_paths: int,
    n_waypoints: int,
    generator: torch.Generator | None = None,
    span_rad: float = 1.0,
    wiggle_rad: float = 0.05,
    margin: float = 0.05,
) -> Tensor:
    """Smooth random joint-space paths inside the limits, whose FK are reachable target paths.

    q(t) = q_a + (q_b - q_a) * smoothstep(t) + wiggle_rad * sin(2π f t + φ), t in [0, 1], with
    q_a uniform in the limits shrunk by ``margin`` of each joint's range at both ends (so the
    sinusoid has room), q_b = q_a + U(-span_rad, span_rad) per joint, f in {1, 2} cycles per
    joint and path, then clamped into the shrunk limits. The joints stay a continuous curve, so
    every path has a solution whose step between waypoints is at most about
    (1.5 span_rad + 2π 2 wiggle_rad) / (n_waypoints - 1).

    Args:
        robot: the arm.
        n_paths, n_waypoints: P >= 1 and T >= 2.
        generator: the source of randomness.
        span_rad: half-width of the uniform joint offset from start to end [rad], >= 0.
        wiggle_rad: the sinusoid's amplitude [rad], >= 0.
        margin: share of each joint's range kept free at both ends, in [0, 0.5).

    Returns:
        (P, T, n) [rad] float64 joint paths.
    """
    p, t = int(n_paths), int(n_waypoints)
    if p != n_paths or p < 1:
        raise ValueError(f"n_paths must be an integer >= 1, got {n_paths!r}")
    if t != n_waypoints or t < 2:
        raise ValueError(f"n_waypoints must be an integer >= 2, got {n_waypoints!r}")
    for name, value in (("span_rad", span_rad), ("wiggle_rad", wiggle_rad)):
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
    if not 0 <= margin < 0.5:
        raise ValueError(f"margin must be in [0, 0.5), got {margin!r}")
    f64 = torch.float64
    lim = robot.limits.to(f64)
    width = lim[:, 1] - lim[:, 0]
    lo, hi = lim[:, 0] + margin * width, lim[:, 1] - margin * width
    n = robot.dof
    u = torch.rand(p, n, generator=generator, dtype=f64)
    q_a = lo + u * (hi - lo)
    offset = (2 * torch.rand(p, n, generator=generator, dtype=f64) - 1) * span_rad
    q_b = torch.minimum(torch.maximum(q_a + offset, lo), hi)
    freq = 1 + torch.randint(0, 2, (p, 1, n), generator=generator).to(f64)
    phase = 2 * math.pi * torch.rand(p, 1, n, generator=generator, dtype=f64)
    s = torch.linspace(0, 1, t, dtype=f64)[None, :, None]  # (1, T, 1)
    smooth = s * s * (3 - 2 * s)
    # the sinusoid starts at 0 so that q(0) = q_a exactly
    wiggle = wiggle_rad * (torch.sin(2 * math.pi * freq * s + phase) - torch.sin(phase))
    q = q_a[:, None] + (q_b - q_a)[:, None] * smooth + wiggle
    return torch.minimum(torch.maximum(q, lo), hi)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def reference_reachable(
    robot: Robot, targets: torch.Tensor, tol_mm: float, rot_tol_deg: float = 1.0
) -> torch.Tensor:
    """(B,) bool: targets a strong LM (50 iterations, 1 + 16 + 64 + 256 seeds) solves. The rest
    are treated as outside the reachable set."""
    strong = LevenbergMarquardt(name="reference", max_iters=50, retries=[16, 64, 256])
    gen = torch.Generator(targets.device).manual_seed(0)
    problem = IKProblem(robot, targets, tol_mm=tol_mm, rot_tol_deg=rot_tol_deg)
    return strong.solve(problem, generator=gen).success


def _solve_per_target(solver: Solver, robot: Robot, targets, cfg) -> dict[str, Any]:
    device = targets.device
    problems = [
        IKProblem(robot, targets[i : i + 1], cfg.tol_mm, cfg.rot_tol_deg, history=True)
        for i in range(targets.shape[0])
    ]
    for _ in range(int(cfg.warmup)):
        solver.solve(problems[0], generator=torch.Generator(device).manual_seed(0))
    qs, its, times, hists = [], [], [], []
    for i, problem in enumerate(tqdm(problems, desc="targets", leave=False)):
        gen = torch.Generator(device).manual_seed(int(cfg.solve_seed) + i)
        _sync(device)
        start = time.perf_counter()
        res = solver.solve(problem, generator=gen)
        _sync(device)
        times.append(time.perf_counter() - start)
        qs.append(res.q.detach().double())
        its.append(res.iterations)
        if res.history_mm is not None:
            hists.append(res.history_mm[:, 0])
    return {
        "q": torch.cat(qs),
        "iterations": torch.cat(its),
        "time_s": torch.tensor(times, dtype=torch.float64),
        "history_mm": pad_histories(hists) if len(hists) == len(problems) else None,
    }


def _solve_batch(solver: Solver, robot: Robot, targets, cfg) -> dict[str, Any]:
    device = targets.device
    problem = IKProblem(robot, targets, cfg.tol_mm, cfg.rot_tol_deg, history=True)
    for _ in range(int(cfg.warmup)):
        solver.solve(problem, generator=torch.Generator(device).manual_seed(0))
    gen = torch.Generator(device).manual_seed(int(cfg.solve_seed))
    _sync(device)
    start = time.perf_counter()
    res = solver.solve(problem, generator=gen)
    _sync(device)
    elapsed = time.perf_counter() - start
    return {
        "q": res.q.detach().double(),
        "iterations": res.iterations,
        "time_s": torch.tensor([elapsed], dtype=torch.float64),
        "history_mm": None if res.history_mm is None else res.history_mm.detach().double().cpu(),
    }


def evaluate(cfg: DictConfig) -> dict[str, Any]:
    """Run one method under the paper's protocol; write metrics.json, table5.csv, the
    convergence curve and TensorBoard scalars. Returns the flat ``eval/...`` metrics."""
    validate(cfg)
    group, node = pick_method(cfg, "eval")
    ecfg = cfg.eval
    device = _device(ecfg.device)
    robot: Robot = build(cfg.robot, "robot")
    solver = build(node, f"{group} config", _convert_="partial")
    if not isinstance(solver, Solver):
        raise ValueError(f"{group} config built a {type(solver).__name__}, not a Solver")
    sampler = build(ecfg.sampler, "eval.sampler")
    targets = sampler.sample(
        robot, int(ecfg.n_targets), generator=torch.Generator().manual_seed(int(ecfg.seed))
    )
    targets = targets.to(device=device, dtype=torch.float64)
    reachable = (
        reference_reachable(robot, targets, ecfg.tol_mm, ecfg.rot_tol_deg)
        if ecfg.reference_check
        else torch.ones(targets.shape[0], dtype=torch.bool, device=device)
    )

    run = (_solve_batch if ecfg.batch else _solve_per_target)(solver, robot, targets, ecfg)
    problem = IKProblem(robot, targets, tol_mm=ecfg.tol_mm, rot_tol_deg=ecfg.rot_tol_deg)
    scored = problem.result(run["q"].to(device))
    limit_ok = robot.within_limits(run["q"])
    row = {
        "method": ecfg.get("label") or getattr(solver, "name", group),
        "mode": "batch" if ecfg.batch else "per_target",
        "robot": robot.name,
        "targets": problem.kind,
        **table5_row(
            scored.err_mm,
            scored.success,
            run["iterations"],
            run["time_s"],
            limit_ok,
            reachable,
            scored.rot_err_deg,
        ),
        "n_unreachable": int((~reachable).sum()),
        "time_s": float(run["time_s"].sum()),
    }
    out_dir = Path(cfg.paths.output_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    curve = None
    if run["history_mm"] is not None:
        curve = convergence_curve(run["history_mm"], scored.success.cpu())
        with atomic_path(out_dir / "history_mm.npy") as tmp, tmp.open("wb") as f:
            np.save(f, run["history_mm"].numpy())
        write_json_atomic(out_dir / "convergence.json", curve)
    rot_deg = scored.rot_err_deg
    write_json_atomic(
        out_dir / "metrics.json",
        {
            "row": row,
            "overrides": _task_overrides(),
            "tuning": OmegaConf.to_container(cfg.tuning, resolve=True) if "tuning" in cfg else None,
            "method_config": OmegaConf.to_container(node, resolve=True),
            "eval": OmegaConf.to_container(ecfg, resolve=True),
            "robot_hash": robot.hash,
            "targets_m": targets.cpu().tolist(),
            "q": run["q"].cpu().tolist(),
            "err_mm": scored.err_mm.cpu().tolist(),
            "rot_err_deg": None if rot_deg is None else rot_deg.cpu().tolist(),
            "success": scored.success.cpu().tolist(),
            "reachable": reachable.cpu().tolist(),
        },
    )
    upsert_csv(
        Path(cfg.paths.log_dir) / "table5.csv",
        row,
        key=("robot", "method", "mode", "targets"),
        columns=TABLE5_COLUMNS,
        key_defaults={"targets": "position"},  # rows from before pose targets
    )
    _tensorboard(out_dir / "tensorboard", row, curve)
    metrics = {f"eval/{k}": v for k, v in row.items() if isinstance(v, int | float)}
    log.info(
        "%s (%s): success %.3f, %.3g ms/target",
        row["method"],
        row["mode"],
        row["success_rate"],
        1000 * row["avg_time_s"],
    )
    return metrics


def _task_overrides() -> list[str]:
    """The command-line overrides of this Hydra job (the swept values of a multirun job)."""
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        return []
    return list(HydraConfig.get().overrides.task)


def _tensorboard(log_dir: Path, row: dict, curve: dict | None) -> None:
    from torch.utils.tensorboard import SummaryWriter

    with SummaryWriter(str(log_dir)) as writer:
        for key, value in row.items():
            if isinstance(value, int | float) and np.isfinite(value):
                writer.add_scalar(f"eval/{key}", value, 0)
        if curve is not None:
            for it, mean, sd in zip(curve["iteration"], curve["mean_mm"], curve["sd_mm"]):
                writer.add_scalar("convergence/err_mm_mean", mean, it)
                writer.add_scalar("convergence/err_mm_mean_plus_sd", mean + sd, it)
                writer.add_scalar("convergence/err_mm_mean_minus_sd", max(mean - sd, 0.0), it)
            from ikml.viz.convergence import plot_convergence

            writer.add_figure("convergence/band", plot_convergence({row["method"]: curve}), 0)


@hydra.main(config_path=str(conf_dir()), config_name="eval", version_base="1.3")
def main(cfg: DictConfig) -> float:
    with cli.failures("eval", cfg):  # bad config or missing checkpoint: one line, no traceback
        metrics = evaluate(cfg)
    width = max(len(k) for k in metrics)
    for key, value in metrics.items():
        print(
            f"{key:<{width}}  {value:.6g}"
            if isinstance(value, float)
            else f"{key:<{width}}  {value}"
        )
    return float(metrics["eval/success_rate"])


if __name__ == "__main__":
    cli.run(main, "eval", "eval", validate)
