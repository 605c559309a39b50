"""`ikml.solve`: the one-call Python API. Method names resolve to configs in ``conf/solver/`` and
``conf/hybrid/`` (`ikml.registry`), so registering a method is adding a YAML file.

Built solvers and robots are cached per process (keyed by method, robot and overrides): composing
a Hydra config costs ~0.1 s, far more than solving one target. Solvers hold no per-call state, so
a cached one returns a fresh result every call; learned predictors re-read their checkpoint when
its files change on disk. `clear_cache` drops everything (e.g. after editing a config file).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import replace
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ikml.cache import KeyedCache
from ikml.collision.pack import collision_scene
from ikml.config import build
from ikml.frames import (
    Framing,
    check_pose_on_low_dof,
    check_transform,
    frame,
    limit_margins,
    margin_robot,
    pose_fit,
    tool_mismatch,
    tool_tolerances,
)
from ikml.inputs import (
    as_real_array,
    check_device,
    check_q_current,
    check_seed,
    check_seeds,
    prepare_targets,
)
from ikml.models.base import RobotMismatchError
from ikml.options import option_float, plain_option
from ikml.problem import DEFAULT_ROT_TOL_DEG, DEFAULT_TOL_MM, IKProblem
from ikml.registry import available_methods, available_robots, check_name, conf_dir, method_group
from ikml.result import IKResult
from ikml.robot import Robot, load_robot
from ikml.solvers.protocol import Solver
from ikml.solvers.ranked import with_objective

__all__ = [
    "as_robot",
    "as_tensor",
    "available_methods",
    "clear_cache",
    "get_solver",
    "resolve_method",
    "solve",
]

_SOLVERS: KeyedCache[Solver] = KeyedCache(256)
_ABSENT = object()  # OmegaConf.select's default: the key is not in the config
_ROBOTS: KeyedCache[Robot] = KeyedCache(64)


def clear_cache() -> None:
    """Forget every cached solver and robot (the next call builds them from the configs)."""
    _SOLVERS.clear()
    _ROBOTS.clear()


def _frozen(value: Any) -> Any:
    """A hashable copy of an override value (lists and dicts included), for the cache key."""
    if isinstance(value, Mapping):
        return tuple(sorted((str(k), _frozen(v)) for k, v in value.items()))
    if isinstance(value, list | tuple):
        return tuple(_frozen(v) for v in value)
    hash(value)
    return value


def get_solver(method: str = "lm", robot: str = "iiwa7", **overrides: Any) -> Solver:
    """The solver of a method, built from its config with top-level options overridden.

    Cached: the same (method, robot, overrides) returns the same instance; treat it as
    read-only (`clear_cache` to rebuild).

    Args:
        method: a name from `available_methods` (``"lm"``, ``"nr"``, ...).
        robot: the robot config name, for configs that refer to it (checkpoint paths).
        **overrides: config keys of the method, e.g. ``max_iters=50``.
    """
    # what the config resolves against is part of the key: the artefact root and the cwd
    # (checkpoint paths), the config folder
    where = (os.environ.get("IKML_ROOT"), os.environ.get("IKML_CONF"), os.getcwd())
    try:
        overrides = {k: plain_option(k, v) for k, v in overrides.items()}
    except ValueError as exc:
        raise ValueError(f"method {method!r}: {exc}") from None
    try:
        key = (method, robot, _frozen(overrides), where)
    except TypeError:  # an unhashable override value: build without caching
        return _build_solver(method, robot, overrides)
    return _SOLVERS.get(key, _build_solver, method, robot, overrides)


def resolve_method(method: str | Solver, robot: str = "iiwa7", **overrides: Any) -> Solver:
    """The solver a caller means: a method name built by `get_solver` with ``overrides``, or a
    built `Solver` as it is (then ``overrides`` must be empty: they are config keys)."""
    if isinstance(method, str):
        return get_solver(method, robot=robot, **overrides)
    if isinstance(method, Solver):
        if overrides:
            raise ValueError(f"overrides {sorted(overrides)} need a method name, not a Solver")
        return method
    raise TypeError(f"method must be a method name or a Solver, got {type(method).__name__}")


def _build_solver(method: str, robot: str, overrides: Mapping[str, Any]) -> Solver:
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from omegaconf import OmegaConf, open_dict

    group = method_group(method)
    check_name(robot, "robot")
    # a robot without a config (a Robot object) still names its checkpoint folders
    has_config = robot in available_robots()
    args = [f"+{group}={method}", f"robot={robot}" if has_config else f"robot.name={robot}"]
    if GlobalHydra.instance().is_initialized():
        cfg = compose("solve", overrides=args)
    else:
        with initialize_config_dir(str(conf_dir()), version_base="1.3"):
            cfg = compose("solve", overrides=args)
    node = cfg[group]
    with open_dict(node):
        for key, value in overrides.items():
            # a nested key whose value is null (``stages.1.threads``) exists all the same
            if OmegaConf.select(node, key, default=_ABSENT) is _ABSENT:
                options = sorted(k for k in node if not str(k).startswith("_"))
                raise ValueError(f"method {method!r} has no option {key!r}; options: {options}")
            OmegaConf.update(node, key, value, merge=False)
    solver = build(node, f"method {method!r}", _convert_="partial")
    if not isinstance(solver, Solver):
        raise ValueError(
            f"config {group}/{method}.yaml built a {type(solver).__name__}, not a Solver"
        )
    return solver


def as_tensor(x: Any, name: str, device: torch.device | None = None) -> Tensor:
    """A caller's array (lists, numpy, tensors: `ikml.inputs.as_real_array`, refused by a
    ValueError naming ``name`` where not real numbers) as a float tensor on ``device`` (None:
    where it is)."""
    arr = as_real_array(x, name)
    t = arr if isinstance(arr, Tensor) else torch.from_numpy(arr)
    if not t.is_floating_point():
        t = t.to(torch.float64)
    return t if device is None else t.to(device)


def as_robot(robot: str | Robot | Mapping) -> tuple[Robot, str]:
    """The robot of a config name, config mapping or `Robot`, and the config name its method
    configs see (checkpoint paths). Robots built from names are cached."""
    if isinstance(robot, str):
        key = (robot, os.environ.get("IKML_CONF"))
        return _ROBOTS.get(key, load_robot, robot), robot
    robot_obj = load_robot(robot)
    return robot_obj, robot_obj.name


def solve(
    targets: Tensor | np.ndarray,
    method: str = "lm",
    robot: str | Robot | Mapping = "iiwa7",
    seeds: Tensor | np.ndarray | None = None,
    seed: int = 0,
    tol_mm: float = DEFAULT_TOL_MM,
    rot_tol_deg: float = DEFAULT_ROT_TOL_DEG,
    device: torch.device | str | None = None,
    *,
    objective: str | None = None,
    q_current: Tensor | np.ndarray | None = None,
    n_solutions: int | None = None,
    q_ref: Tensor | np.ndarray | None = None,
    joint_weights: Any = None,
    n_hypotheses: int | None = None,
    min_distance_rad: float | None = None,
    base_pose: Tensor | np.ndarray | None = None,
    tool_offset: Tensor | np.ndarray | None = None,
    limit_margin_rad: float | None = None,
    limit_margin_m: float | None = None,
    pose_on_low_dof: str = "warn",
    world: Any = None,
    self_collision: bool = False,
    collision_margin_m: float = 0.0,
    **overrides: Any,
) -> IKResult:
    """Solve IK for a batch of targets.

    Args:
        targets: (B, 3) flange positions [m], (B, 4, 4) flange poses, or (B, 6) positions +
            the direction the flange z axis must point along (`IKProblem`); numpy or torch.
        method: a name from `available_methods`.
        robot: a robot config name, a robot config mapping or a `Robot`.
        seeds: optional (B, n) or (B, S, n) initial joint vectors [rad].
        seed: seeds the random generator (random restarts, populations).
        tol_mm: success threshold on position error [mm]; rot_tol_deg on orientation [deg]
            (defaults 1 mm and 0.01 rad: `ikml.problem.DEFAULT_TOL_MM`, ``DEFAULT_ROT_TOL_DEG``).
        device: where to solve: ``"cpu"``, ``"cuda[:i]"``, ``"auto"`` or a ``torch.device``
            (default: where `targets` are).
        objective: ``"speed"`` (the first solution, the default), ``"closest"`` to
            ``q_current``, ``"posture"`` (nearest ``q_ref``) or ``"manipulability"``: TRAC-IK's
            solve types, as a ranking over ``n_hypotheses`` refined start points per target
            (`ikml.solvers.ranked`); ``joint_weights`` (n,) weigh the joint distances.
        q_current: (B, n) [rad] the arm's current joints: the first seed (a warm start)
            under every objective, and what ``closest`` measures against.
        n_solutions: up to this many distinct solutions per target in
            ``IKResult.solutions`` (B, K, n), NaN rows where fewer were found (distinct =
            farther apart than ``min_distance_rad``, max over joints).
        base_pose: (4, 4) or (B, 4, 4) [m] the pose of the robot's base in the world frame
            the targets are given in (one for all, or one per target); q is unchanged, and so
            are the errors (`ikml.frames`).
        tool_offset: (4, 4) [m] a tool frame in the flange frame: the targets are the tool's.
            Pose targets are solved as flange poses (any method); position and axis targets on
            ``robot.with_tool(tool_offset)`` (methods without a learned predictor only).
        limit_margin_rad: keep every revolute joint this far [rad] inside its limits (>= 0;
            ``limit_margin_m`` [m] for prismatic joints): the solve runs within the shrunk
            limits, and the result reports ``limit_margin_rad`` / ``limit_margin_m`` (B,), each
            solution's distance to the original limits. None (default): neither happens; 0.0:
            the margins are reported, the limits kept.
        pose_on_low_dof: a full pose (B, 4, 4) on an arm of fewer than 6 joints: ``"warn"``
            (once per robot), ``"error"`` (ValueError) or ``"ignore"``.
        world: obstacles in the robot's base frame [m, rad]: an `ikml.World`, a mapping of its
            keyword arguments, a YAML file or a scene name of ``conf/world/``
            (``"table_shelf"``); the chain's root link is never checked against it.
        self_collision: also keep the arm's links apart (its collision model's pairs).
        collision_margin_m: with either, success needs every distance >= this [m]; the
            result reports ``min_distance_m`` and ``collision_free`` (B,). lm and nr step away
            from contacts inside the compiled loop; every method's answers are judged.
        **overrides: options of the method's config, e.g. ``max_iters=50``.

    Returns:
        An `IKResult` with the best q (B, n) per target.
    """
    robot_obj, name = as_robot(robot)
    seed = check_seed(seed)
    check_pose_on_low_dof(pose_on_low_dof)
    dev = None if device is None else check_device(device)
    targets_t = as_tensor(targets, "targets", dev)
    framed = not (base_pose is None and tool_offset is None and limit_margin_rad is None
                  and limit_margin_m is None)  # fmt: skip
    if framed:
        # the world and tool frames and the shrunk limits: nothing of it runs unless asked
        checked = prepare_targets(targets_t)
        tool = None if tool_offset is None else check_transform(tool_offset, "tool_offset")
        framing = frame(
            margin_robot(robot_obj, limit_margin_rad, limit_margin_m), checked,
            None if base_pose is None else check_transform(base_pose, "base_pose", len(checked)),
            tool, margins=limit_margin_rad is not None or limit_margin_m is not None,
        )  # fmt: skip
        tols = (tol_mm, rot_tol_deg)
        if framing.rescore:  # the flange's, tighter: the tool within the caller's
            tols = tool_tolerances(
                option_float("tol_mm", tol_mm, 0.0, low_open=True),
                option_float("rot_tol_deg", rot_tol_deg, 0.0, low_open=True),
                tool,
            )  # fmt: skip
        problem = IKProblem(framing.robot, framing.targets, tol_mm=tols[0], rot_tol_deg=tols[1])
    else:
        problem = IKProblem(robot_obj, targets_t, tol_mm=tol_mm, rot_tol_deg=rot_tol_deg)
    if world is not None or self_collision:
        problem = replace(problem, scene=collision_scene(
            robot_obj, problem.robot, world, self_collision, collision_margin_m))  # fmt: skip
    if problem.kind == "pose" and robot_obj.dof < 6:
        pose_fit(robot_obj, pose_on_low_dof)
    seeds_t = None if seeds is None else as_tensor(seeds, "seeds", targets_t.device)
    q_now = None if q_current is None else as_tensor(q_current, "q_current", targets_t.device)
    solver = with_objective(
        get_solver(method, robot=name, **overrides), objective, n_solutions, q_ref=q_ref,
        joint_weights=joint_weights, n_hypotheses=n_hypotheses, min_distance_rad=min_distance_rad,
    )  # fmt: skip
    generator = torch.Generator(device=targets_t.device).manual_seed(seed)
    if not framed:
        if q_now is None:
            return solver.solve(problem, seeds_t, generator=generator)
        return solver.solve(problem, seeds_t, generator=generator, q_current=q_now)
    return _solve_framed(solver, problem, framing, robot_obj, seeds_t, q_now, generator, method,
                         tol_mm, rot_tol_deg)  # fmt: skip


def _solve_framed(
    solver: Solver,
    problem: IKProblem,
    framing: Framing,
    robot: Robot,
    seeds: Tensor | None,
    q_current: Tensor | None,
    generator: torch.Generator,
    method: str,
    tol_mm: float,
    rot_tol_deg: float,
) -> IKResult:
    """`solve` of a `Framing`: seeds and q_current checked against the robot's own limits and
    clamped into the solve's, the tool's pose errors re-scored (to the caller's tolerances
    ``tol_mm``, ``rot_tol_deg``), the margins reported."""
    if framing.robot is not robot:
        # seeds may lie in the margin (the arm's current joints near a limit): checked against
        # the limits the caller knows, then clamped into the shrunk ones, never refused there
        b, dev = problem.batch_size, problem.targets.device
        if seeds is not None:
            seeds = framing.robot.clamp(check_seeds(robot, seeds, b, dev))
        if q_current is not None:
            q_current = framing.robot.clamp(check_q_current(robot, q_current, b, dev))
    kw = {} if q_current is None else {"q_current": q_current}
    try:
        res = solver.solve(problem, seeds, generator=generator, **kw)
    except RobotMismatchError as exc:
        if not framing.tool_solved:
            raise
        raise tool_mismatch(exc, framing, f"method {method!r}") from exc
    if framing.rescore:
        tool = IKProblem(framing.tool_robot, framing.tool_targets, tol_mm, rot_tol_deg)
        scored = tool.result(res.q)
        res = replace(res, err_mm=scored.err_mm, rot_err_deg=scored.rot_err_deg,
                      success=scored.success)  # fmt: skip
    if framing.margins:
        m_rad, m_m = limit_margins(robot, res.q)
        res = replace(res, limit_margin_rad=m_rad, limit_margin_m=m_m)
    return res
