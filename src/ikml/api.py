"""`ikml.solve`: the one-call Python API. Method names resolve to configs in ``conf/solver/`` and
``conf/hybrid/``, so registering a method is adding a YAML file."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ikml.config import build
from ikml.paths import check_name, conf_dir, valid_name
from ikml.robot import Robot, load_robot
from ikml.solvers.base import Solver
from ikml.types import IKProblem, IKResult

__all__ = ["available_methods", "get_solver", "solve"]

_GROUPS = ("solver", "hybrid")


def available_methods() -> list[str]:
    """Every method name `solve` accepts (the config files of ``solver/`` and ``hybrid/``)."""
    names = {p.stem for g in _GROUPS for p in (conf_dir() / g).glob("*.yaml")}
    return sorted(names)


def _method_group(method: str) -> str:
    check_name(method, "method")
    for group in _GROUPS:
        if (conf_dir() / group / f"{method}.yaml").is_file():
            return group
    raise ValueError(f"unknown method {method!r}; available: {available_methods()}")


def get_solver(method: str = "lm", robot: str = "iiwa7", **overrides: Any) -> Solver:
    """Build the solver of a method from its config, with top-level options overridden.

    Args:
        method: a name from `available_methods` (``"lm"``, ``"nr"``, ...).
        robot: the robot config name, for configs that refer to it (checkpoint paths).
        **overrides: config keys of the method, e.g. ``max_iters=50``.
    """
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from omegaconf import OmegaConf, open_dict

    group = _method_group(method)
    check_name(robot, "robot")
    if GlobalHydra.instance().is_initialized():
        cfg = compose("solve", overrides=[f"+{group}={method}", f"robot={robot}"])
    else:
        with initialize_config_dir(str(conf_dir()), version_base="1.3"):
            cfg = compose("solve", overrides=[f"+{group}={method}", f"robot={robot}"])
    node = cfg[group]
    with open_dict(node):
        for key, value in overrides.items():
            if OmegaConf.select(node, key) is None and key not in node:
                options = sorted(k for k in node if not str(k).startswith("_"))
                raise ValueError(f"method {method!r} has no option {key!r}; options: {options}")
            OmegaConf.update(node, key, value, merge=False)
    solver = build(node, f"method {method!r}", _convert_="partial")
    if not isinstance(solver, Solver):
        raise ValueError(
            f"config {group}/{method}.yaml built a {type(solver).__name__}, not a Solver"
        )
    return solver


def _as_tensor(x: Any, name: str, device: torch.device | str | None) -> Tensor:
    if isinstance(x, Tensor):
        t = x
    elif isinstance(x, np.ndarray | list | tuple):
        try:
            arr = np.asarray(x)
        except (TypeError, ValueError) as exc:  # ragged nested lists
            raise ValueError(f"{name} must be a numeric array: {exc}") from exc
        if arr.dtype.kind not in "biuf":  # complex, strings, objects: nothing to cast silently
            raise ValueError(f"{name} must be real numbers, got dtype {arr.dtype}")
        t = torch.as_tensor(arr)
    else:
        raise TypeError(f"{name} must be a torch.Tensor or numpy array, got {type(x).__name__}")
    if t.is_complex() or t.dtype == torch.bool:
        raise ValueError(f"{name} must be real numbers, got dtype {t.dtype}")
    if not t.is_floating_point():
        t = t.to(torch.float64)
    return t if device is None else t.to(device)


def solve(
    targets: Tensor | np.ndarray,
    method: str = "lm",
    robot: str | Robot | Mapping = "iiwa7",
    seeds: Tensor | np.ndarray | None = None,
    seed: int = 0,
    tol_mm: float = 1.0,
    rot_tol_deg: float = 1.0,
    device: torch.device | str | None = None,
    **overrides: Any,
) -> IKResult:
    """Solve IK for a batch of targets.

    Args:
        targets: (B, 3) flange positions [m], or (B, 4, 4) flange poses; numpy or torch.
        method: a name from `available_methods`.
        robot: a robot config name, a robot config mapping or a `Robot`.
        seeds: optional (B, n) or (B, S, n) initial joint vectors [rad].
        seed: seeds the random generator (random restarts, populations).
        tol_mm: success threshold on position error [mm]; rot_tol_deg on orientation [deg].
        device: where to solve (default: where `targets` are).
        **overrides: options of the method's config, e.g. ``max_iters=50``.

    Returns:
        An `IKResult` with the best q (B, n) per target.
    """
    robot_obj = load_robot(robot)
    targets_t = _as_tensor(targets, "targets", device)
    problem = IKProblem(robot_obj, targets_t, tol_mm=tol_mm, rot_tol_deg=rot_tol_deg)
    seeds_t = None if seeds is None else _as_tensor(seeds, "seeds", targets_t.device)
    name = robot if isinstance(robot, str) else robot_obj.name
    if not valid_name(name) or not (conf_dir() / "robot" / f"{name}.yaml").is_file():
        name = "iiwa7"
    solver = get_solver(method, robot=name, **overrides)
    generator = torch.Generator(device=targets_t.device).manual_seed(int(seed))
    return solver.solve(problem, seeds_t, generator=generator)
