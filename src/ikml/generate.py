"""`python -m ikml.generate`: the dataset stage.

Generates (or reuses) ``${paths.data_dir}/<robot>/<data.name>/``, draws the workspace figures
(paper Figs. 2-3) into ``${paths.output_dir}/figures/`` and writes ``summary.json`` there.
`generate(cfg)` does the work and is what tests call; `main` is the Hydra shell around it.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import hydra
import torch
from omegaconf import DictConfig

from ikml import cli
from ikml.config import build, get_int
from ikml.files import write_json_atomic
from ikml.registry import check_name, conf_dir
from ikml.robot import robot_config_name

__all__ = ["format_summary", "generate", "main", "validate"]

log = logging.getLogger(__name__)


def validate(cfg: DictConfig) -> None:
    """The options this stage reads, checked before anything runs (ValueError names it)."""
    from ikml.data import data_spec

    check_name(robot_config_name(cfg), "robot")  # a URDF config's null name: derived
    data_spec(cfg.data)
    get_int(cfg, "n_figure_points", 1)
    get_int(cfg, "seed", 0)
    if not isinstance(cfg.get("force"), bool) or not isinstance(cfg.get("figures"), bool):
        raise ValueError(
            f"force and figures must be true or false, got {cfg.force!r}, {cfg.figures!r}"
        )


def _figures(cfg: DictConfig, robot, ds, out_dir: Path) -> list[str]:
    from ikml.figures import plot_sampling, plot_task_space
    from ikml.targets import sample_ball, sample_paper_eq5, sample_sphere

    n = int(cfg.n_figure_points)
    if n <= 0:
        raise ValueError(f"n_figure_points must be > 0, got {n}")
    gen = torch.Generator().manual_seed(int(cfg.seed))
    pos = torch.cat([ds.pos_train, ds.pos_test])
    pick = torch.randperm(pos.shape[0], generator=gen)[:n]
    sampler = build(cfg.sampler, "sampler")
    reachable = sampler.sample(robot, n, generator=gen)
    fig2 = plot_task_space(robot, pos[pick], out_dir / "fig2_task_space.png", reachable_m=reachable)
    samples = {
        "uniform in volume: r = R·U^(1/3)": (sample_sphere(robot, n, gen), 1.0 / 3.0),
        "paper eq. 5: r = sqrt(U·R²)": (sample_paper_eq5(robot, n, gen), 0.5),
        "naive: r = R·U": (sample_ball(robot, n, 1.0, gen), 1.0),
    }
    fig3 = plot_sampling(robot, samples, out_dir / "fig3_sampling.png")
    return [str(fig2), str(fig3)]


def generate(cfg: DictConfig) -> dict[str, Any]:
    """Build or reuse the dataset of ``cfg.robot`` x ``cfg.data``, draw the figures, summarise.

    Returns:
        A flat summary: ``data/id``, ``data/path``, ``data/generated`` (False when reused),
        ``data/rows``, ``data/n_train``, ``data/n_test``, ``data/pos_min_m``, ``data/pos_max_m``
        ((3,) lists), ``data/fk_check_max_dev_m``, ``robot/name``, ``robot/hash``,
        ``robot/reach_m``, ``robot/shoulder_m``, ``figures`` (PNG paths), ``time_s``.
    """
    from ikml.data import prepare_dataset
    from ikml.robot import load_robot

    t0 = time.perf_counter()
    validate(cfg)
    robot = load_robot(cfg.robot)
    ds, generated = prepare_dataset(robot, cfg.data, cfg.paths.data_dir, force=bool(cfg.force))
    pos = torch.cat([ds.pos_train, ds.pos_test])
    out_dir = Path(cfg.paths.output_dir)
    figures = _figures(cfg, robot, ds, out_dir / "figures") if cfg.figures else []
    summary = {
        "data/id": ds.id,
        "data/path": str(ds.path),
        "data/generated": generated,
        "data/rows": ds.n_train + ds.n_test,
        "data/n_train": ds.n_train,
        "data/n_test": ds.n_test,
        "data/pos_min_m": pos.min(dim=0).values.tolist(),
        "data/pos_max_m": pos.max(dim=0).values.tolist(),
        "data/fk_check_max_dev_m": ds.meta["fk"]["check_vs_pytorch_kinematics"]["max_dev_m"],
        "robot/name": robot.name,
        "robot/hash": robot.hash,
        "robot/reach_m": robot.reach_m,
        "robot/shoulder_m": robot.shoulder_m.tolist(),
        "figures": figures,
        "time_s": time.perf_counter() - t0,
    }
    write_json_atomic(out_dir / "summary.json", summary)
    return summary


def format_summary(summary: dict[str, Any]) -> str:
    """A few human-readable lines of a `generate` summary."""
    lo, hi = summary["data/pos_min_m"], summary["data/pos_max_m"]
    ranges = ", ".join(f"{a} [{lo[i]:+.3f}, {hi[i]:+.3f}]" for i, a in enumerate("xyz"))
    lines = [
        f"dataset {summary['data/id']} ({'generated' if summary['data/generated'] else 'reused'})",
        f"  path      {summary['data/path']}",
        f"  rows      {summary['data/rows']:,} (train {summary['data/n_train']:,}, "
        f"test {summary['data/n_test']:,})",
        f"  positions {ranges} m",
        f"  robot     {summary['robot/name']} (hash {summary['robot/hash']}), reach "
        f"{summary['robot/reach_m']:.3f} m from shoulder "
        f"({', '.join(f'{v:.3f}' for v in summary['robot/shoulder_m'])}) m",
        f"  fk check  max |fast - pytorch-kinematics| = {summary['data/fk_check_max_dev_m']:.1e} m",
    ]
    lines += [f"  figure    {p}" for p in summary["figures"]]
    lines.append(f"  time      {summary['time_s']:.2f} s")
    return "\n".join(lines)


@hydra.main(config_path=str(conf_dir()), config_name="generate", version_base="1.3")
def main(cfg: DictConfig) -> None:
    """Hydra entry point: run `generate` and print its summary."""
    with cli.failures("generate", cfg):  # bad config or data: one line, no traceback
        summary = generate(cfg)
    print(format_summary(summary))


if __name__ == "__main__":
    cli.run(main, "generate", "generate", validate)
