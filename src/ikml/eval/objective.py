"""The eval stage's objective wiring: ``eval.objective`` and its options applied to the solver.

Checked before the run, then the built solver wrapped as they ask; the one place the stage reaches
`ikml.objectives` and `ikml.solvers.ranked`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from omegaconf import DictConfig

from ikml.config import get_float, get_int
from ikml.objectives import get_objective
from ikml.robot import Robot
from ikml.solvers import Solver
from ikml.solvers.ranked import with_objective

__all__ = ["check_objective_options", "joint_vector", "objective_solver"]


def joint_vector(cfg: DictConfig, key: str, dof: int | None = None) -> np.ndarray | None:
    """``eval.<key>``: null, or a list of finite numbers (of ``dof`` of them when given).

    Returns:
        (n,) float64, or None.
    """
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


def check_objective_options(cfg: DictConfig) -> None:
    """``eval.objective`` and the options it reads (ValueError names the bad one); the joint
    vectors' lengths need the robot and are checked when the solver is wrapped."""
    ecfg = cfg.eval
    get_objective(ecfg.get("objective", "speed"), "eval.objective")
    for key in ("n_hypotheses", "n_solutions"):
        if ecfg.get(key) is not None:
            get_int(cfg, f"eval.{key}", 1)
    get_float(cfg, "eval.min_distance_rad")
    if get_float(cfg, "eval.noise_rad") < 0:
        raise ValueError(f"eval.noise_rad must be >= 0, got {ecfg.noise_rad}")
    joint_vector(cfg, "q_ref")
    weights = joint_vector(cfg, "joint_weights")
    if weights is not None and (weights < 0).any():
        raise ValueError(f"eval.joint_weights must be >= 0, got {weights.tolist()}")


def objective_solver(cfg: DictConfig, robot: Robot, solver: Solver) -> Solver:
    """The solver as ``eval.objective`` and ``eval.n_solutions`` ask (unchanged for speed with
    one solution), named ``<method>:<objective>[:k<K>]`` in the table."""
    ecfg = cfg.eval
    objective = get_objective(ecfg.get("objective", "speed"), "eval.objective")
    k = ecfg.get("n_solutions")
    if objective.name == "speed" and k is None:
        return solver
    options: dict[str, Any] = {"n_hypotheses": ecfg.get("n_hypotheses")}
    if objective.reference_name is not None:  # a distance to a reference: weighted joints
        options["joint_weights"] = joint_vector(cfg, "joint_weights", robot.dof)
    if objective.reference_name == "q_ref":
        q_ref = joint_vector(cfg, "q_ref", robot.dof)
        # no reference given: the middle of the limits, the posture farthest from them all
        options["q_ref"] = robot.limits.double().mean(dim=1).numpy() if q_ref is None else q_ref
    if k is not None:
        options["min_distance_rad"] = float(ecfg.min_distance_rad)
    base = getattr(solver, "name", type(solver).__name__)
    name = f"{base}:{objective.name}" + ("" if k is None else f":k{int(k)}")
    return with_objective(solver, objective, None if k is None else int(k), name=name, **options)
