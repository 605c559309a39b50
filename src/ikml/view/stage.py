"""The view stage: options, the viewer a config describes (`build_viewer`), the entry point."""

from __future__ import annotations

import math
import time

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from ikml.cli import failures, stage_options
from ikml.config import build, get_float, get_int
from ikml.extras import MissingExtra, require
from ikml.method import pick_method
from ikml.options import option_float
from ikml.registry import conf_dir
from ikml.robot import Robot
from ikml.solvers import Solver
from ikml.view.app import IKViewer
from ikml.view.server import check_host

__all__ = ["build_viewer", "main", "validate", "view_world"]


def _dataset_points(cfg: DictConfig, robot: Robot, n: int, gen: torch.Generator):
    from ikml.data import load_dataset

    if cfg.get("data") is None or n <= 0:
        return None, "no dataset configured (data=<name>)"
    try:
        ds = load_dataset(robot, cfg.data, cfg.paths.data_dir)
    except ValueError as exc:
        return None, str(exc)
    pos = torch.cat([ds.pos_train, ds.pos_test])
    pick = torch.randperm(pos.shape[0], generator=gen)[:n]
    return pos[pick].numpy(), f"dataset {ds.id}"


def validate(cfg: DictConfig) -> None:
    """Every view option this stage reads, checked before anything runs (ValueError names it)."""
    vcfg = stage_options(
        cfg,
        "view",
        flags=("full_pose", "warm_start", "show_workspace", "show_dataset", "self_collision"),
    )
    check_host(vcfg.get("host"))
    port = get_int(cfg, "view.port", 0)
    if port > 65535:
        raise ValueError(f"view.port must be an integer in 0..65535, got {port}")
    get_int(cfg, "view.seed", 0)
    get_int(cfg, "view.n_workspace_points", 0)
    get_int(cfg, "view.n_dataset_points", 0)
    get_float(cfg, "view.tol_mm", positive=True)
    get_float(cfg, "view.rot_tol_deg", positive=True)
    get_float(cfg, "view.screenshot_settle_s")
    target = vcfg.get("target")
    if target is not None:
        values = list(target) if not isinstance(target, str | int | float) else [target]
        if len(values) != 3 or not all(
            isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
            for v in values
        ):
            raise ValueError(f"view.target must be [x, y, z] in metres, got {target!r}")
    size = list(vcfg.get("screenshot_size") or [])
    if len(size) != 2 or not all(isinstance(v, int) and v > 0 for v in size):
        raise ValueError(f"view.screenshot_size must be [width, height] in pixels, got {size}")
    option_float("view.collision_margin_m", vcfg.get("collision_margin_m"), -0.05, 1.0)
    view_world(cfg)


def view_world(cfg: DictConfig):
    """The `World` of ``view.world`` (a scene name of ``conf/world/``, a YAML path or a
    mapping of obstacles), or None for null; a ValueError naming the option otherwise."""
    from ikml.collision.pack import as_world

    world = cfg.view.get("world")
    if world is None:
        return None
    if isinstance(world, DictConfig):
        world = OmegaConf.to_container(world, resolve=True)
    elif not isinstance(world, str):
        raise ValueError(
            f"view.world must be a scene name of conf/world, a YAML path or null, got {world!r}"
        )
    try:
        return as_world(world)
    except ValueError as exc:
        raise ValueError(f"view.world: {exc}") from None


def build_viewer(cfg: DictConfig) -> IKViewer:
    """The viewer of a ``view`` config: robot, method, server options, point clouds, and the
    collision scene its solves keep to (``view.world``, ``view.self_collision``,
    ``view.collision_margin_m``)."""
    from ikml.targets import sample_reachable

    require("viser", "view", "ikml.view")
    validate(cfg)
    group, node = pick_method(cfg, "view")
    vcfg = cfg.view
    robot: Robot = build(cfg.robot, "robot")
    solver = build(node, group, _convert_="partial")
    if not isinstance(solver, Solver):
        raise ValueError(f"{group} config built a {type(solver).__name__}, not a Solver")
    gen = torch.Generator().manual_seed(int(vcfg.seed))
    n_ws = int(vcfg.n_workspace_points)
    workspace = sample_reachable(robot, n_ws, gen)[0].numpy() if n_ws > 0 else None
    dataset, note = _dataset_points(cfg, robot, int(vcfg.n_dataset_points), gen)
    target = None if vcfg.get("target") is None else np.asarray(list(vcfg.target), dtype=float)
    return IKViewer(
        robot,
        solver,
        host=str(vcfg.host),
        port=int(vcfg.port),
        full_pose=bool(vcfg.full_pose),
        warm_start=bool(vcfg.warm_start),
        tol_mm=float(vcfg.tol_mm),
        rot_tol_deg=float(vcfg.rot_tol_deg),
        target_m=target,
        workspace_m=workspace,
        dataset_m=dataset,
        dataset_note="" if dataset is not None else note,
        seed=int(vcfg.seed),
        method_name=str(getattr(solver, "name", group)),
        show_workspace=bool(vcfg.show_workspace),
        show_dataset=bool(vcfg.show_dataset),
        world=view_world(cfg),
        self_collision=bool(vcfg.self_collision),
        collision_margin_m=float(vcfg.collision_margin_m),
    )


@hydra.main(config_path=str(conf_dir()), config_name="view", version_base="1.3")
def main(cfg: DictConfig) -> None:
    with failures("view", cfg):  # bad config or missing checkpoint: one line, no traceback
        try:
            viewer = build_viewer(cfg)
        except MissingExtra as exc:
            raise ValueError(str(exc)) from None
    try:
        if cfg.view.get("screenshot"):
            from ikml.figures.browser import screenshot

            url = f"http://127.0.0.1:{viewer.port}/"
            out = screenshot(
                url,
                cfg.view.screenshot,
                size=tuple(cfg.view.screenshot_size),
                wait_text="Joints",
                settle_s=float(cfg.view.screenshot_settle_s),
            )
            print(f"ikml.view: screenshot of {url} -> {out}")
            return
        print(
            f"ikml.view: {viewer.method_name} on {viewer.robot.name} at {viewer.url} "
            "(Ctrl+C to stop)",
            flush=True,
        )
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.close()
