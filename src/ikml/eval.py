"""`python -m ikml.eval hybrid=<name>` or `solver=<name>`: the paper's protocol, Table 5.

The paper (section III.B.3): 100 random targets from the workspace sphere, the same for every
method, success = error < 1 mm. Per-target mode times each target alone, as the paper did;
``eval.batch=true`` solves all targets in one batched call and reports throughput. Sphere targets
that even a strong reference solve cannot reach are counted (``n_unreachable``): they fail for every
method alike.

``eval.targets=pose`` (or ``axis``) runs the same protocol on full flange poses (B, 4, 4) (or
position + tool-axis direction, (B, 6)) of joint vectors uniform within the limits; success then
also needs the rotation error below ``eval.rot_tol_deg``, and the rows carry rotation columns.

``eval.objective=closest|posture|manipulability`` ranks several refined hypotheses per target by
that objective (`ikml.solvers.ranked`); ``closest`` measures against ``q_current``, a strong
reference solve's answer plus Gaussian noise of ``eval.noise_rad`` (clamped into the limits): a
configuration near the target's solution set, as an arm's current joints are. ``eval.n_solutions
=K`` asks for K distinct solutions per target. The rows gain the columns that apply
(`ikml.tables.table5.objective_columns`).

``eval.targets=path`` is the path protocol: ``eval.n_targets`` smooth random paths of
``eval.path.n_waypoints`` waypoints (FK of `sample_joint_paths`, so every path has a solution),
solved by `ikml.solve_path` from each path's first joints; a path succeeds when every waypoint is
solved, no step is flagged a flip, and every step is within ``eval.path.max_step_rad``
(`ikml.tables.table5.path_columns`).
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
from ikml.objectives import OBJECTIVES, manipulability
from ikml.problem import DEFAULT_ROT_TOL_DEG, IKProblem
from ikml.registry import available_methods, check_name, conf_dir
from ikml.robot import Robot, robot_config_name
from ikml.solvers import LevenbergMarquardt, Solver
from ikml.solvers.ranked import with_objective
from ikml.tables.table5 import (
    TABLE5_COLUMNS,
    convergence_curve,
    objective_columns,
    pad_histories,
    path_columns,
    table5_row,
)
from ikml.targets import TARGET_KINDS

#: ``eval.targets``: the target kinds of `IKProblem`, and paths of them
EVAL_TARGETS = (*TARGET_KINDS, "path")

__all__ = ["evaluate", "main", "sample_joint_paths", "validate"]

log = logging.getLogger(__name__)


def _device(name: object) -> torch.device:
    """``eval.device``: ``auto``, ``cpu``, ``cuda`` or ``cuda:<i>``."""
    return check_device(name, "eval.device")


def validate(cfg: DictConfig) -> None:
    """Every eval option this stage reads, checked before anything runs (ValueError names it)."""
    pick_method(cfg, "eval")
    check_name(robot_config_name(cfg), "robot")  # a URDF config's null name: derived
    get_int(cfg, "eval.n_targets", 1)
    get_int(cfg, "eval.seed", 0)
    get_int(cfg, "eval.solve_seed", 0)
    get_int(cfg, "eval.warmup", 0)
    get_float(cfg, "eval.tol_mm", positive=True)
    get_float(cfg, "eval.rot_tol_deg", positive=True)
    ecfg = cfg.eval
    if ecfg.get("targets") not in EVAL_TARGETS:
        raise ValueError(
            f"eval.targets must be one of {list(EVAL_TARGETS)}, got {ecfg.get('targets')!r}"
        )
    objective = ecfg.get("objective", "speed")
    if objective not in OBJECTIVES:
        raise ValueError(f"eval.objective must be one of {list(OBJECTIVES)}, got {objective!r}")
    for key in ("n_hypotheses", "n_solutions"):
        if ecfg.get(key) is not None:
            get_int(cfg, f"eval.{key}", 1)
    get_float(cfg, "eval.min_distance_rad")
    if get_float(cfg, "eval.noise_rad") < 0:
        raise ValueError(f"eval.noise_rad must be >= 0, got {ecfg.noise_rad}")
    _joint_vector(cfg, "q_ref")
    weights = _joint_vector(cfg, "joint_weights")
    if weights is not None and (weights < 0).any():
        raise ValueError(f"eval.joint_weights must be >= 0, got {weights.tolist()}")
    if ecfg.targets == "path":
        if objective != "speed" or ecfg.get("n_solutions") is not None:
            raise ValueError(
                "eval.targets=path ranks each waypoint by closeness to the previous one: "
                f"eval.objective must be speed and eval.n_solutions null, got {objective!r} "
                f"and {ecfg.get('n_solutions')!r}"
            )
        get_int(cfg, "eval.path.n_waypoints", 2)
        get_float(cfg, "eval.path.max_step_rad", positive=True)
        for key in ("span_rad", "wiggle_rad"):
            if get_float(cfg, f"eval.path.{key}") < 0:
                raise ValueError(f"eval.path.{key} must be >= 0, got {ecfg.path[key]}")
        if ecfg.path.get("kind") not in TARGET_KINDS:
            raise ValueError(
                f"eval.path.kind must be one of {list(TARGET_KINDS)}, got {ecfg.path.get('kind')!r}"
            )
        name = OmegaConf.select(cfg, f"{pick_method(cfg, 'eval')[0]}.name")
        if name not in available_methods():
            raise ValueError(
                f"eval.targets=path solves by method name; {name!r} is not one of "
                f"{available_methods()}"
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


def _joint_vector(cfg: DictConfig, key: str, dof: int | None = None) -> np.ndarray | None:
    """``eval.<key>``: null, or a list of finite numbers (of ``dof`` of them when given)."""
    value = cfg.eval.get(key)
    if value is None:
        return None
    values = list(value) if not isinstance(value, str | int | float) else [value]
    if not values or not all(
        isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in values
    ):
        raise ValueError(f"eval.{key} must be null or a list of finite numbers, got {value!r}")
    if dof is not None and len(values) != dof:
        raise ValueError(f"eval.{key} must have {dof} values (one per joint), got {len(values)}")
    return np.asarray(values, dtype=np.float64)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def reference_solve(
    robot: Robot,
    targets: torch.Tensor,
    tol_mm: float,
    rot_tol_deg: float = DEFAULT_ROT_TOL_DEG,
    scene=None,
):
    """A strong LM (50 iterations, 1 + 16 + 64 + 256 seeds) on the targets: its `IKResult`.
    The targets it does not solve are treated as outside the reachable set (with a collision
    ``scene``: those it finds no collision-free solution of)."""
    strong = LevenbergMarquardt(name="reference", max_iters=50, retries=[16, 64, 256])
    gen = torch.Generator(targets.device).manual_seed(0)
    problem = IKProblem(robot, targets, tol_mm=tol_mm, rot_tol_deg=rot_tol_deg, scene=scene)
    return strong.solve(problem, generator=gen)


def eval_scene(cfg: DictConfig, robot: Robot):
    """The collision scene of an eval run: the ``world`` group (``world=table_shelf``, a scene of
    conf/world/) or ``eval.world`` (a name, a YAML path or a mapping), ``eval.self_collision``
    and ``eval.collision_margin_m``; None when nothing is checked."""
    from ikml.collision.pack import collision_scene
    from ikml.collision.world import World

    ecfg = cfg.eval
    world = World.from_config(cfg.get("world")) if cfg.get("world") is not None else None
    if world is None and ecfg.get("world") is not None:
        node = ecfg.world
        world = node if isinstance(node, str) else World.from_config(node)
    return collision_scene(robot, robot, world, bool(ecfg.get("self_collision", False)),
                           ecfg.get("collision_margin_m", 0.0))  # fmt: skip


def _collision_columns(scored, cfg: DictConfig) -> dict:
    """Table 5's collision columns: the scene, the share of collision-free answers and their
    median smallest distance [mm]; only ``world`` = "-" without a scene (part of the row key,
    so a method's rows with and without a world sit side by side)."""
    if scored.min_distance_m is None:
        return {"world": "-"}
    world = cfg.get("world")
    name = (world.get("name") if world is not None else None) or cfg.eval.get("world") or "-"
    return {
        "world": str(name) if isinstance(name, str) else "mapping",
        "self_collision": bool(cfg.eval.get("self_collision", False)),
        "collision_free": float(scored.collision_free.double().mean()),
        "min_distance_mm_p50": float(scored.min_distance_m.double().median() * 1000.0),
    }


def reference_reachable(
    robot: Robot, targets: torch.Tensor, tol_mm: float, rot_tol_deg: float = DEFAULT_ROT_TOL_DEG
) -> torch.Tensor:
    """(B,) bool: the targets `reference_solve` solves."""
    return reference_solve(robot, targets, tol_mm, rot_tol_deg).success


def _train_time_s(solver: Solver) -> float:
    """The training time [s] of the solver's learned predictors (a hybrid's stages, the solver
    an objective wraps), from their checkpoints' metadata; NaN when it has none."""
    found, todo = [], [solver]
    while todo:
        s = todo.pop()
        todo += list(getattr(s, "stages", ()))
        todo += [w for w in (getattr(s, "inner", None), getattr(s, "solver", None)) if w]
        predictor = getattr(s, "predictor", None)
        meta = getattr(predictor, "meta", None) if predictor is not None else None
        t = (meta or {}).get("metrics", {}).get("train_time_s") if isinstance(meta, dict) else None
        if isinstance(t, int | float):
            found.append(float(t))
    return float(sum(found)) if found else math.nan


def _solve_per_target(solver: Solver, robot: Robot, targets, cfg, q_current=None,
                      scene=None) -> dict:  # fmt: skip
    device = targets.device
    extra = (lambda i: {}) if q_current is None else (lambda i: {"q_current": q_current[i : i + 1]})
    problems = [
        IKProblem(robot, targets[i : i + 1], cfg.tol_mm, cfg.rot_tol_deg, history=True,
                  scene=scene)
        for i in range(targets.shape[0])
    ]
    for _ in range(int(cfg.warmup)):
        solver.solve(problems[0], generator=torch.Generator(device).manual_seed(0), **extra(0))
    qs, its, times, hists, cands = [], [], [], [], []
    for i, problem in enumerate(tqdm(problems, desc="targets", leave=False)):
        gen = torch.Generator(device).manual_seed(int(cfg.solve_seed) + i)
        _sync(device)
        start = time.perf_counter()
        res = solver.solve(problem, generator=gen, **extra(i))
        _sync(device)
        times.append(time.perf_counter() - start)
        qs.append(res.q.detach().double())
        its.append(res.iterations)
        cands.append(res.candidates)
        if res.history_mm is not None:
            hists.append(res.history_mm[:, 0])
    return {
        "q": torch.cat(qs),
        "iterations": torch.cat(its),
        "time_s": torch.tensor(times, dtype=torch.float64),
        "history_mm": pad_histories(hists) if len(hists) == len(problems) else None,
        "candidates": None if cands[0] is None else torch.cat(cands),
    }


def _solve_batch(solver: Solver, robot: Robot, targets, cfg, q_current=None,
                 scene=None) -> dict:  # fmt: skip
    device = targets.device
    problem = IKProblem(robot, targets, cfg.tol_mm, cfg.rot_tol_deg, history=True, scene=scene)
    extra = {} if q_current is None else {"q_current": q_current}
    for _ in range(int(cfg.warmup)):
        solver.solve(problem, generator=torch.Generator(device).manual_seed(0), **extra)
    gen = torch.Generator(device).manual_seed(int(cfg.solve_seed))
    _sync(device)
    start = time.perf_counter()
    res = solver.solve(problem, generator=gen, **extra)
    _sync(device)
    elapsed = time.perf_counter() - start
    return {
        "q": res.q.detach().double(),
        "iterations": res.iterations,
        "time_s": torch.tensor([elapsed], dtype=torch.float64),
        "history_mm": None if res.history_mm is None else res.history_mm.detach().double().cpu(),
        "candidates": res.candidates,
    }


def evaluate(cfg: DictConfig) -> dict[str, Any]:
    """Run one method under the paper's protocol (or the path protocol); write metrics.json,
    table5.csv, the convergence curve and TensorBoard scalars. Returns the flat ``eval/...``
    metrics."""
    validate(cfg)
    group, node = pick_method(cfg, "eval")
    ecfg = cfg.eval
    device = _device(ecfg.device)
    robot: Robot = build(cfg.robot, "robot")
    solver = build(node, f"{group} config", _convert_="partial")
    if not isinstance(solver, Solver):
        raise ValueError(f"{group} config built a {type(solver).__name__}, not a Solver")
    out_dir = Path(cfg.paths.output_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if ecfg.targets == "path":
        row, saved, curve = _evaluate_paths(cfg, group, node, robot, device)
    else:
        row, saved, curve = _evaluate_targets(cfg, robot, solver, device, out_dir)
    row = {"method": ecfg.get("label") or row.pop("method"), **row}
    write_json_atomic(
        out_dir / "metrics.json",
        {
            "row": row,
            "overrides": _task_overrides(),
            "tuning": OmegaConf.to_container(cfg.tuning, resolve=True) if "tuning" in cfg else None,
            "method_config": OmegaConf.to_container(node, resolve=True),
            "eval": OmegaConf.to_container(ecfg, resolve=True),
            "robot_hash": robot.hash,
            **saved,
        },
    )
    upsert_csv(
        Path(cfg.paths.log_dir) / "table5.csv",
        row,
        key=("robot", "method", "mode", "targets", "world"),
        columns=TABLE5_COLUMNS,
        # rows from before pose targets, and from before worlds (or without one)
        key_defaults={"targets": "position", "world": "-"},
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


def _objective_solver(cfg: DictConfig, robot: Robot, solver: Solver) -> Solver:
    """The solver as ``eval.objective`` and ``eval.n_solutions`` ask (unchanged for speed with
    one solution), named ``<method>:<objective>[:k<K>]`` in the table."""
    ecfg = cfg.eval
    objective, k = ecfg.get("objective", "speed"), ecfg.get("n_solutions")
    if objective == "speed" and k is None:
        return solver
    options: dict[str, Any] = {"n_hypotheses": ecfg.get("n_hypotheses")}
    if objective in ("closest", "posture"):
        options["joint_weights"] = _joint_vector(cfg, "joint_weights", robot.dof)
    if objective == "posture":
        q_ref = _joint_vector(cfg, "q_ref", robot.dof)
        # no reference given: the middle of the limits, the posture farthest from them all
        options["q_ref"] = robot.limits.double().mean(dim=1).numpy() if q_ref is None else q_ref
    if k is not None:
        options["min_distance_rad"] = float(ecfg.min_distance_rad)
    base = getattr(solver, "name", type(solver).__name__)
    name = f"{base}:{objective}" + ("" if k is None else f":k{int(k)}")
    return with_objective(solver, objective, None if k is None else int(k), name=name, **options)


def _evaluate_targets(cfg, robot: Robot, solver: Solver, device, out_dir: Path):
    """The paper's protocol on single targets: (row, what metrics.json keeps, curve)."""
    ecfg = cfg.eval
    objective = ecfg.get("objective", "speed")
    solver = _objective_solver(cfg, robot, solver)
    sampler = build(ecfg.sampler, "eval.sampler")
    targets = sampler.sample(
        robot, int(ecfg.n_targets), generator=torch.Generator().manual_seed(int(ecfg.seed))
    )
    targets = targets.to(device=device, dtype=torch.float64)
    scene = eval_scene(cfg, robot)
    reference = None
    if ecfg.reference_check or objective == "closest":
        reference = reference_solve(robot, targets, ecfg.tol_mm, ecfg.rot_tol_deg, scene)
    reachable = (
        reference.success
        if ecfg.reference_check
        else torch.ones(targets.shape[0], dtype=torch.bool, device=device)
    )
    q_current = None
    if objective == "closest":
        # the arm's current joints: near one solution of the target (the reference's answer,
        # the best effort where there is none), off it by Gaussian noise
        gen = torch.Generator().manual_seed(int(ecfg.seed) + 1)
        anchor = reference.q.detach().double().cpu()
        noise = float(ecfg.noise_rad) * torch.randn(anchor.shape, generator=gen, dtype=anchor.dtype)
        q_current = robot.clamp(anchor + noise).to(device)

    run = (_solve_batch if ecfg.batch else _solve_per_target)(
        solver, robot, targets, ecfg, q_current, scene
    )
    problem = IKProblem(robot, targets, tol_mm=ecfg.tol_mm, rot_tol_deg=ecfg.rot_tol_deg,
                        scene=scene)  # fmt: skip
    q = run["q"].to(device)
    scored = problem.result(q)
    limit_ok = robot.within_limits(run["q"])
    q_cpu = run["q"].detach().double().cpu()
    dist = found = None
    if q_current is not None:
        weights = _joint_vector(cfg, "joint_weights", robot.dof)
        w = (
            torch.ones(robot.dof, dtype=torch.float64)
            if weights is None
            else torch.from_numpy(weights)
        )
        dist = ((q_cpu - q_current.cpu()) ** 2 * w).sum(dim=1).sqrt()
    if run["candidates"] is not None:
        found = (~torch.isnan(run["candidates"].detach().cpu()).any(dim=2)).sum(dim=1)
    row = {
        "method": getattr(solver, "name", type(solver).__name__),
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
        "train_time_s": _train_time_s(solver),
        "objective": objective,
        **objective_columns(scored.success, manipulability(robot, q_cpu), dist, found),
        **_collision_columns(scored, cfg),
    }
    curve = None
    if run["history_mm"] is not None:
        curve = convergence_curve(run["history_mm"], scored.success.cpu())
        with atomic_path(out_dir / "history_mm.npy") as tmp, tmp.open("wb") as f:
            np.save(f, run["history_mm"].numpy())
        write_json_atomic(out_dir / "convergence.json", curve)
    rot_deg = scored.rot_err_deg
    saved = {
        "targets_m": targets.cpu().tolist(),
        "q": q_cpu.tolist(),
        "err_mm": scored.err_mm.cpu().tolist(),
        "rot_err_deg": None if rot_deg is None else rot_deg.cpu().tolist(),
        "success": scored.success.cpu().tolist(),
        "reachable": reachable.cpu().tolist(),
        "q_current": None if q_current is None else q_current.cpu().tolist(),
        "solutions_found": None if found is None else found.tolist(),
    }
    return row, saved, curve


def _targets_of(robot: Robot, q: Tensor, kind: str) -> Tensor:
    """FK of q (N, n) as targets of ``kind``: (N, 3), (N, 4, 4) or (N, 6) (flange z axis)."""
    pose = robot.fk_pose(q)
    if kind == "pose":
        return pose
    if kind == "position":
        return pose[:, :3, 3].contiguous()
    return torch.cat([pose[:, :3, 3], pose[:, :3, 2]], dim=1)


def _method_overrides(group: str, name: str, node: DictConfig, robot_name: str) -> dict:
    """The options of the method's config that differ from its file (command-line overrides
    such as ``hybrid.stages.1.max_iters=50``, the run's artefact root), as `get_solver`'s
    dotted keys: `ikml.solve_path` builds its method by name."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from ikml.registry import available_robots

    # as get_solver composes it: a robot without a config still names its checkpoint folders
    known = robot_name in available_robots()
    args = [f"+{group}={name}", f"robot={robot_name}" if known else f"robot.name={robot_name}"]
    if GlobalHydra.instance().is_initialized():
        stock = compose("solve", overrides=args)[group]
    else:
        with initialize_config_dir(str(conf_dir()), version_base="1.3"):
            stock = compose("solve", overrides=args)[group]
    mine = OmegaConf.to_container(node, resolve=True)
    theirs = OmegaConf.to_container(stock, resolve=True)
    out: dict[str, Any] = {}

    def walk(a: dict, b: dict, prefix: str) -> None:
        for key, value in a.items():
            dotted = f"{prefix}{key}"
            if isinstance(value, dict) and isinstance(b.get(key), dict):
                walk(value, b[key], dotted + ".")
            elif key not in b or b[key] != value:
                out[dotted] = value

    walk(mine, theirs, "")
    return out


def _evaluate_paths(cfg, group: str, node: DictConfig, robot: Robot, device):
    """The path protocol: (row, what metrics.json keeps, None)."""
    from ikml.trajectory import solve_path

    ecfg, pcfg = cfg.eval, cfg.eval.path
    n_paths, n_way, n = int(ecfg.n_targets), int(pcfg.n_waypoints), robot.dof
    gen = torch.Generator().manual_seed(int(ecfg.seed))
    q_paths = sample_joint_paths(robot, n_paths, n_way, gen, float(pcfg.span_rad),
                                 float(pcfg.wiggle_rad))  # fmt: skip
    flat = _targets_of(robot, q_paths.reshape(-1, n), pcfg.kind)
    targets = flat.reshape(n_paths, n_way, *flat.shape[1:]).to(device)
    q0 = q_paths[:, 0].to(device)
    name = str(node.name)
    options = dict(
        method=name,
        robot=robot,
        max_step_rad=float(pcfg.max_step_rad),
        tol_mm=float(ecfg.tol_mm),
        rot_tol_deg=float(ecfg.rot_tol_deg),
        seed=int(ecfg.solve_seed),
        **_method_overrides(group, name, node, robot.name),
    )
    for _ in range(int(ecfg.warmup)):
        solve_path(targets[0, :2], q0[0], **options)
    if ecfg.batch:
        _sync(device)
        res = solve_path(targets, q0, **options)
        _sync(device)
        q, flips, time_s = res.q, res.flips, torch.tensor([res.time_s], dtype=torch.float64)
    else:  # each path alone, timed alone; its time shared by its waypoints
        qs, fl, times = [], [], []
        for i in tqdm(range(n_paths), desc="paths", leave=False):
            _sync(device)
            start = time.perf_counter()
            res = solve_path(targets[i], q0[i], **options)
            _sync(device)
            times.append(time.perf_counter() - start)
            qs.append(res.q)
            fl.append(res.flips)
        q, flips = torch.stack(qs), torch.stack(fl)
        time_s = torch.tensor(times, dtype=torch.float64).repeat_interleave(n_way) / n_way
    q = q.detach().double().cpu()
    problem = IKProblem(robot, flat.to(device), tol_mm=ecfg.tol_mm, rot_tol_deg=ecfg.rot_tol_deg)
    scored = problem.result(q.reshape(-1, n).to(device))
    step = robot.joint_delta(q[:, 1:], q[:, :-1]).abs().amax(dim=2)  # (P, T - 1), the answer
    success = scored.success.cpu().reshape(n_paths, n_way)
    row = {
        "method": name,
        "mode": "batch" if ecfg.batch else "per_target",
        "robot": robot.name,
        "targets": "path",
        **table5_row(
            scored.err_mm,
            scored.success,
            torch.full((n_paths * n_way,), math.nan),  # solve_path reports no iterations
            time_s,
            robot.within_limits(q.reshape(-1, n)),
            None,
            scored.rot_err_deg,
        ),
        "n_unreachable": 0,  # FK of joint paths inside the limits: every waypoint has a solution
        "time_s": float(time_s.sum()),
        "objective": "closest",  # solve_path ranks each waypoint by closeness to the previous
        **objective_columns(scored.success, manipulability(robot, q.reshape(-1, n))),
        **path_columns(success, flips.cpu(), step, float(pcfg.max_step_rad)),
    }
    rot_deg = scored.rot_err_deg
    saved = {
        "targets_m": targets.cpu().tolist(),
        "q": q.tolist(),
        "q_true": q_paths.tolist(),
        "err_mm": scored.err_mm.cpu().reshape(n_paths, n_way).tolist(),
        "rot_err_deg": None if rot_deg is None else rot_deg.cpu().reshape(n_paths, n_way).tolist(),
        "success": success.tolist(),
        "flips": flips.cpu().tolist(),
        "step_rad": step.tolist(),
    }
    return row, saved, None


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
