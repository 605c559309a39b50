"""The eval stage's run: its options checked, one method built and evaluated, its results written.

`validate` checks every option before anything runs; `evaluate` builds the method once and runs
it under the target or the path protocol, then writes metrics.json, its ``table5.csv`` row and
TensorBoard scalars; `run_stage` is what the command line runs.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from ikml import cli
from ikml.config import build, get_float, get_int
from ikml.eval.objective import check_objective_options, objective_solver
from ikml.eval.targets import evaluate_targets
from ikml.eval.trajectory import check_path_options, evaluate_paths
from ikml.files import upsert_csv, write_json_atomic
from ikml.inputs import check_device
from ikml.method import pick_method
from ikml.registry import check_name
from ikml.robot import Robot, robot_config_name
from ikml.solvers import Solver
from ikml.tables.table5 import TABLE5_COLUMNS
from ikml.targets import TARGET_KINDS

#: ``eval.targets``: the target kinds of `IKProblem`, and paths of them
EVAL_TARGETS = (*TARGET_KINDS, "path")

#: the columns that key a table5.csv row: one row per (robot, method or label, mode, ...)
TABLE5_KEY = ("robot", "method", "mode", "targets", "world")

__all__ = ["EVAL_TARGETS", "TABLE5_KEY", "evaluate", "labelled_row", "run_stage", "validate"]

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
    check_objective_options(cfg)
    if ecfg.targets == "path":
        check_path_options(cfg)
    for flag in ("batch", "reference_check"):
        if not isinstance(cfg.eval.get(flag), bool):
            raise ValueError(f"eval.{flag} must be true or false, got {cfg.eval.get(flag)!r}")
    _device(cfg.eval.device)
    label = cfg.eval.get("label")
    if label is not None:
        check_name(label, "eval.label")


def labelled_row(row: dict[str, Any], label: str | None) -> dict[str, Any]:
    """The row as table5.csv keys it: ``method`` is ``label`` when one is given (so labelled
    runs of one method keep a row each), ``method_name`` is always the method's own name."""
    rest = {k: v for k, v in row.items() if k != "method"}
    return {"method": label or row["method"], "method_name": row["method"], **rest}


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
    solver = objective_solver(cfg, robot, solver)
    out_dir = Path(cfg.paths.output_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if ecfg.targets == "path":
        row, saved, curve = evaluate_paths(cfg, robot, solver, device)
    else:
        row, saved, curve = evaluate_targets(cfg, robot, solver, device, out_dir)
    row = labelled_row(row, ecfg.get("label"))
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
        key=TABLE5_KEY,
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


def run_stage(cfg: DictConfig) -> float:
    """The stage's command-line run: `evaluate`, its metrics printed; the success rate.
    Expected errors (a bad config, a missing checkpoint) end in one line, no traceback."""
    with cli.failures("eval", cfg):
        metrics = evaluate(cfg)
    width = max(len(k) for k in metrics)
    for key, value in metrics.items():
        print(
            f"{key:<{width}}  {value:.6g}"
            if isinstance(value, float)
            else f"{key:<{width}}  {value}"
        )
    return float(metrics["eval/success_rate"])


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
            from ikml.figures.convergence import plot_convergence

            writer.add_figure("convergence/band", plot_convergence({row["method"]: curve}), 0)
