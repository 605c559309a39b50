"""`python -m ikml.report`: one self-contained HTML page (and Markdown) from the runs in outputs/.

It collects Table 4 (``outputs/table4.csv``, written by ``ikml.train``), Table 5
(``outputs/table5.csv``, written by ``ikml.eval``) beside the paper's numbers, the average
convergence graphs with SD bands (``convergence.json`` of the newest eval run of each method),
the tuning graphs of the ``conf/sweep/`` multiruns when they exist (time in green, fitness in
blue), a 3-D plot of the arm in a solved pose, the decision tree's first three layers, and the
workspace figures of the newest ``ikml.generate`` run. The paper's numbers come from
`ikml.tables.paper`, the figures from `ikml.figures`. Units as the tables: mm and s.
"""

from __future__ import annotations

import base64
import csv
import html
import json
import logging
from pathlib import Path
from typing import Any

import hydra
import numpy as np
import torch
from omegaconf import DictConfig

from ikml import cli
from ikml.config import build
from ikml.files import atomic_path
from ikml.registry import conf_dir
from ikml.robot import Robot
from ikml.tables.paper import paper_table4_row, paper_table5_row

__all__ = ["build_report", "check_log_dir", "main", "tuning_table", "validate"]

log = logging.getLogger(__name__)

# (header, our column, the paper's key): a cell shows ours when the column is set, else the paper's
T4_COLUMNS = [
    ("model", "model", None),
    ("inputs", "inputs", None),
    ("r²", "r2", None),
    ("r² (paper)", None, "r2"),
    ("abs r² (paper's quirk)", "r2_abs", None),
    ("r² angle-wrapped", "r2_angle", None),
    ("MSE rad²", "mse_rad2", None),
    ("MSE (paper)", None, "mse_rad2"),
    ("avg fitness mm", "fitness_mm", None),
    ("p50 mm", "fitness_mm_p50", None),
    ("avg fitness mm (paper)", None, "fitness_mm"),
    ("avg rot deg", "rot_fitness_deg", None),
    ("p50 rot deg", "rot_fitness_deg_p50", None),
    ("train s", "train_time_s", None),
    ("infer s / 10⁴", "infer_time_s_per_1e4", None),
    ("tree depth", "tree_depth", None),
]
T5_COLUMNS = [
    ("method", "method", None),
    ("mode", "mode", None),
    ("targets", "targets", None),
    ("n", "n_targets", None),
    ("iters", "iterations", None),
    ("iters (paper)", None, "iterations"),
    ("best mm", "best_fitness_mm", None),
    ("worst mm", "worst_fitness_mm", None),
    ("worst mm (paper)", None, "worst_fitness_mm"),
    ("avg mm", "avg_fitness_mm", None),
    ("weighted mm", "weighted_fitness_mm", None),
    ("SD mm", "sd_mm", None),
    ("p50 rot deg", "rot_err_deg_p50", None),
    ("worst rot deg", "worst_rot_err_deg", None),
    ("best s", "best_time_s", None),
    ("worst s", "worst_time_s", None),
    ("avg s", "avg_time_s", None),
    ("avg s reachable", "avg_time_reachable_s", None),
    ("avg s (paper)", None, "avg_time_s"),
    ("success", "success_rate", None),
    ("success reachable", "success_rate_reachable", None),
    ("success (paper)", None, "success_rate"),
    ("unreachable", "n_unreachable", None),
    ("limit viol.", "limit_violations", None),
]


def _row(columns, ours: dict, paper: dict) -> list:
    return [ours.get(key) if key else paper.get(pkey) for _, key, pkey in columns]


def _read_csv(path: Path) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def _fmt(value: Any) -> str:
    try:
        v = float(value)
    except (TypeError, ValueError):
        return "" if value is None else str(value)
    if np.isnan(v):
        return "–"
    if v != 0 and (abs(v) < 1e-3 or abs(v) >= 1e5):
        return f"{v:.3g}"
    return f"{v:.4g}"


def _newest_runs(log_dir: Path, task: str, robot: str) -> dict[str, Path]:
    """``"method (mode)"`` (``"method (mode, pose)"`` for pose and axis targets) -> the newest
    run directory of ``task`` on ``robot`` holding a metrics.json."""
    found: dict[str, tuple[float, Path]] = {}
    for metrics in (log_dir / task).glob("**/metrics.json"):
        try:
            row = json.loads(metrics.read_text())["row"]
        except (KeyError, ValueError):
            continue
        if row.get("robot", robot) != robot:
            continue
        kind = row.get("targets") or "position"
        key = f"{row['method']} ({row['mode']}{'' if kind == 'position' else ', ' + kind})"
        stamp = metrics.stat().st_mtime
        if key not in found or stamp > found[key][0]:
            found[key] = (stamp, metrics.parent)
    return {k: v[1] for k, v in sorted(found.items())}


def _tree_figure(ckpt_dir: Path, robot: Robot):
    """The fitted decision tree's first three layers, or None without a tree checkpoint."""
    folder = ckpt_dir / robot.name / "tree"
    if not (folder / "meta.json").is_file():
        return None
    from ikml.figures.tree import plot_tree_layers
    from ikml.models import load_predictor

    return plot_tree_layers(load_predictor(folder, robot))


def tuning_table(log_dir: Path, robot: str | None = None) -> dict[str, list[dict[str, Any]]]:
    """Aggregate the section III.A tuning sweeps (``conf/sweep/``) from their multirun jobs.

    Jobs of one multirun that differ only in ``eval.solve_seed`` are the repeated runs of one
    node (the sweeps run five: ``conf/sweep/_base/tuning.yaml``). Per node, the paper's rule,
    stated here and nowhere else (the sweep configs carry no aggregation keys): the best fitness
    of the runs (a run's fitness is its mean final error over the targets [mm]) and the mean
    time of the fastest two runs [s]. Jobs are recognised by the ``tuning`` node a sweep adds.

    Only the jobs on ``robot`` (a name) count when it is given.

    Returns:
        sweep name -> rows ``{params: {key: value}, best_fitness_mm, time_s, runs}``.
    """
    out: dict[str, list[dict[str, Any]]] = {}
    for sweep_dir in sorted((log_dir / "eval" / "multiruns").glob("*")):
        nodes: dict[tuple, dict[str, Any]] = {}
        name = None
        for metrics in sorted(sweep_dir.glob("*/metrics.json")):
            m = json.loads(metrics.read_text())
            if not m.get("tuning") or robot not in (None, m["row"].get("robot", robot)):
                continue
            params = {}
            for o in m.get("overrides", []):
                key, _, value = o.partition("=")
                if key.startswith("+sweep"):
                    name = value
                elif key.startswith("solver."):
                    params[key.removeprefix("solver.")] = value
            node = nodes.setdefault(tuple(sorted(params.items())), {"params": params, "runs": []})
            node["runs"].append((float(np.mean(m["err_mm"])), float(m["row"]["time_s"])))
        if not nodes or name is None:
            continue
        rows = []
        for node in nodes.values():
            fits = [f for f, _ in node["runs"]]
            times = sorted(t for _, t in node["runs"])
            rows.append(
                {
                    "params": node["params"],
                    "best_fitness_mm": min(fits),
                    "time_s": float(np.mean(times[:2])),
                    "runs": len(node["runs"]),
                }
            )
        out[name] = rows
    return out


def _table(headers: list[str], rows: list[list[Any]]) -> tuple[str, str]:
    """(html, markdown) of one table."""
    h = "<table><tr>" + "".join(f"<th>{html.escape(c)}</th>" for c in headers) + "</tr>"
    for r in rows:
        h += "<tr>" + "".join(f"<td>{html.escape(_fmt(v))}</td>" for v in r) + "</tr>"
    h += "</table>"
    md = "| " + " | ".join(headers) + " |\n|" + "---|" * len(headers) + "\n"
    md += "".join("| " + " | ".join(_fmt(v) for v in r) + " |\n" for r in rows)
    return h, md


def build_report(log_dir: Path, ckpt_dir: Path, robot: Robot, out_dir: Path) -> dict[str, Any]:
    """Write ``report.html`` (figures embedded) and ``report.md`` (+ PNGs) into ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    sections: list[tuple[str, str, str]] = []  # (title, html, markdown)
    figures: dict[str, bytes] = {}

    t4 = [r for r in _read_csv(log_dir / "table4.csv") if r.get("robot", robot.name) == robot.name]
    rows4 = [_row(T4_COLUMNS, r, paper_table4_row(r.get("model", ""))) for r in t4]
    sections.append(
        ("Table 4: learned predictors", *_table([c[0] for c in T4_COLUMNS], rows4))
        if rows4
        else (
            "Table 4: learned predictors",
            "<p>no table4.csv yet: run <code>python -m ikml.train model=tree</code></p>",
            "No table4.csv yet: run `python -m ikml.train model=tree`.\n",
        )
    )

    t5 = [r for r in _read_csv(log_dir / "table5.csv") if r.get("robot", robot.name) == robot.name]
    t5.sort(key=lambda r: (r.get("targets") or "position", r["mode"] != "per_target", r["method"]))
    rows5 = [_row(T5_COLUMNS, r, paper_table5_row(r.get("method_name") or r["method"])) for r in t5]
    sections.append(
        ("Table 5: methods on the paper's protocol", *_table([c[0] for c in T5_COLUMNS], rows5))
        if rows5
        else (
            "Table 5",
            "<p>no table5.csv yet: run <code>python -m ikml.eval hybrid=dtnr</code></p>",
            "No table5.csv yet: run `python -m ikml.eval hybrid=dtnr`.\n",
        )
    )

    from ikml.figures.arm import plot_arm
    from ikml.figures.canvas import png_bytes
    from ikml.figures.convergence import plot_convergence_grid
    from ikml.figures.tuning import plot_tuning

    runs = _newest_runs(log_dir, "eval", robot.name)
    curves = {}
    for key, run in runs.items():
        path = run / "convergence.json"
        if path.is_file():
            curves[key] = json.loads(path.read_text())
    # one panel per method: its per-target run (the paper's protocol), else its batch run
    per_target = {k.removesuffix(" (per_target)") for k in curves if k.endswith("(per_target)")}
    curves = {
        k.removesuffix(" (per_target)"): v
        for k, v in curves.items()
        if k.endswith("(per_target)") or k.removesuffix(" (batch)") not in per_target
    }
    if curves:
        figures["convergence"] = png_bytes(plot_convergence_grid(curves))

    solved = None
    for run in runs.values():
        m = json.loads((run / "metrics.json").read_text())
        q = m.get("q")
        if q and any(m["success"]):
            i = m["success"].index(True)
            solved = (m["row"]["method"], torch.tensor(q[i]), torch.tensor(m["targets_m"][i]))
            break
    if solved is not None:
        figures["arm"] = png_bytes(
            plot_arm(robot, solved[1], solved[2], f"{solved[0]}: a solved target")
        )
    tree = _tree_figure(ckpt_dir, robot)
    if tree is not None:
        figures["tree"] = png_bytes(tree)
    for name, rows in tuning_table(log_dir, robot.name).items():
        fig = plot_tuning(name, rows)
        if fig is not None:
            figures[f"tuning: {name}"] = png_bytes(fig)
    gen = sorted((log_dir / "generate").glob("**/figures/*.png"), key=lambda p: p.stat().st_mtime)
    for png in {p.stem: p for p in gen}.values():
        figures[f"workspace: {png.stem}"] = png.read_bytes()

    body = "".join(f"<h2>{html.escape(t)}</h2>{h}" for t, h, _ in sections)
    md = "# ikml report\n\n" + "".join(f"## {t}\n\n{m}\n" for t, _, m in sections)
    for name, data in figures.items():
        b64 = base64.b64encode(data).decode()
        body += f"<h2>{html.escape(name)}</h2><img src='data:image/png;base64,{b64}'/>"
        fname = "fig_" + "".join(c if c.isalnum() else "_" for c in name) + ".png"
        with atomic_path(out_dir / fname) as tmp:
            tmp.write_bytes(data)
        md += f"## {name}\n\n![{name}]({fname})\n\n"
    page = (
        "<!doctype html><html><head><meta charset='utf-8'><title>ikml report</title><style>"
        "body{font-family:sans-serif;margin:2em;max-width:1400px}table{border-collapse:"
        "collapse;font-size:12px}td,th{border:1px solid #ccc;padding:3px 6px;text-align:"
        "right}th{background:#eee}img{max-width:100%}</style></head><body><h1>ikml report"
        f"</h1><p>robot <b>{html.escape(robot.name)}</b> (hash {robot.hash}); paper numbers "
        "from Adediran &amp; Ameen, Tables 4 and 5.</p>" + body + "</body></html>"
    )
    with atomic_path(out_dir / "report.html") as tmp:
        tmp.write_text(page)
    with atomic_path(out_dir / "report.md") as tmp:
        tmp.write_text(md)
    return {
        "html": str(out_dir / "report.html"),
        "markdown": str(out_dir / "report.md"),
        "tables": [t for t, _, _ in sections],
        "figures": list(figures),
    }


def check_log_dir(log_dir: Path) -> None:
    """ValueError unless ``log_dir`` holds something to report (tables or stage runs)."""
    if not log_dir.is_dir():
        raise ValueError(f"paths.log_dir {str(log_dir)!r} does not exist; nothing to report")
    found = [n for n in ("table4.csv", "table5.csv") if (log_dir / n).is_file()]
    found += [n for n in ("eval", "train", "generate") if any((log_dir / n).glob("**/*.json"))]
    if not found:
        raise ValueError(
            f"paths.log_dir {str(log_dir)!r} has no table4.csv, table5.csv or stage runs; run "
            "`python -m ikml.train` or `python -m ikml.eval` first"
        )


def validate(cfg: DictConfig) -> None:
    """Refuse a report of nothing before Hydra makes a run folder."""
    check_log_dir(Path(cfg.paths.log_dir))


@hydra.main(config_path=str(conf_dir()), config_name="report", version_base="1.3")
def main(cfg: DictConfig) -> None:
    with cli.failures("report", cfg):
        robot = build(cfg.robot, "robot")
        log_dir = Path(cfg.paths.log_dir)
        check_log_dir(log_dir)
        out = build_report(log_dir, Path(cfg.paths.ckpt_dir), robot, Path(cfg.out_dir))
    print(f"report: {out['html']}\n        {out['markdown']}")
    print(f"tables: {', '.join(out['tables'])}\nfigures: {', '.join(out['figures'])}")


if __name__ == "__main__":
    cli.run(main, "report", "report", validate)
