"""`python -m ikml.report`: one self-contained HTML page (and Markdown) from the runs in outputs/.

It collects Table 4 (``outputs/table4.csv``, written by ``ikml.train``), Table 5
(``outputs/table5.csv``, written by ``ikml.eval``) beside the paper's numbers, the average
convergence graphs with SD bands (``convergence.json`` of the newest eval run of each method),
the tuning graphs of the ``conf/sweep/`` multiruns when they exist (time in green, fitness in
blue), a 3-D plot of the arm in a solved pose, the decision tree's
first three layers, and the workspace figures of the newest ``ikml.generate`` run.
"""

from __future__ import annotations

import base64
import csv
import html
import io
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

__all__ = ["PAPER_TABLE4", "PAPER_TABLE5", "build_report", "main", "tuning_table", "validate"]

log = logging.getLogger(__name__)

# The paper's Table 4 (100,000 random samples): r² on validation, MSE, average fitness [mm].
PAPER_TABLE4 = {
    "linear": {"r2": 0.00752, "mse": 3.2210, "avg_fitness_mm": 782},
    "poly": {"r2": -0.03298, "mse": 3.3524, "avg_fitness_mm": 719},
    "tree": {"r2": -0.76185, "mse": 5.7142, "avg_fitness_mm": 24},
    "ffnn": {"r2": 0.09713, "mse": 2.9307, "avg_fitness_mm": 665},
}

# The paper's Table 5 (100 targets): iterations, worst fitness [mm], average time [s], success.
PAPER_TABLE5 = {
    "dtnr": {
        "iterations": 15,
        "worst_fitness_mm": 1051,
        "avg_time_s": 0.0075,
        "success_rate": 0.84,
    },
    "nr": {"iterations": 30, "worst_fitness_mm": 424, "avg_time_s": 0.0279, "success_rate": 0.99},
    "nm": {"iterations": 799, "worst_fitness_mm": 84.5, "avg_time_s": 0.1648, "success_rate": 0.94},
    "sa": {"iterations": 321, "worst_fitness_mm": 36.8, "avg_time_s": 2.2358, "success_rate": 0.92},
    "pso": {"iterations": 20, "worst_fitness_mm": 71.9, "avg_time_s": 1.5648, "success_rate": 0.94},
    "qpso": {
        "iterations": 302,
        "worst_fitness_mm": 13.9,
        "avg_time_s": 0.8720,
        "success_rate": 0.84,
    },
    "ccd": {
        "iterations": 300,
        "worst_fitness_mm": 213.2,
        "avg_time_s": 5.4192,
        "success_rate": 0.41,
    },
    "afsa": {
        "iterations": 41,
        "worst_fitness_mm": 212.8,
        "avg_time_s": 0.8155,
        "success_rate": 0.47,
    },
    "ga": {"iterations": 100, "worst_fitness_mm": 0.778, "avg_time_s": 22.751, "success_rate": 1.0},
    "de": {
        "iterations": 100,
        "worst_fitness_mm": 1.132,
        "avg_time_s": 22.565,
        "success_rate": 0.99,
    },
}
_PAPER_ALIASES = {"dtnr_paper": "dtnr", "lm": "nr"}
# Appendix 1: polynomial degree sweep (r², MSE, average fitness [mm]).
for _deg, (_r2, _mse, _fit) in {
    4: (0.04502, 3.0975, 683),
    5: (0.04531, 3.0965, 684),
    6: (0.05501, 3.0651, 667),
    7: (0.05265, 3.0727, 652),
    8: (0.03326, 3.1356, 650),
    9: (0.04330, 3.1031, 690),
    10: (-0.5960, 5.1749, 698),
}.items():
    PAPER_TABLE4[f"poly_d{_deg}"] = {"r2": _r2, "mse": _mse, "avg_fitness_mm": _fit}

# (header, our column, the paper's key): a cell shows ours when the column is set, else the paper's
T4_COLUMNS = [
    ("model", "model", None),
    ("r²", "r2", None),
    ("r² (paper)", None, "r2"),
    ("abs r² (paper's quirk)", "r2_abs", None),
    ("r² angle-wrapped", "r2_angle", None),
    ("MSE rad²", "mse_rad2", None),
    ("MSE (paper)", None, "mse"),
    ("avg fitness mm", "fitness_mm", None),
    ("p50 mm", "fitness_mm_p50", None),
    ("avg fitness mm (paper)", None, "avg_fitness_mm"),
    ("train s", "train_time_s", None),
    ("infer s / 10⁴", "infer_time_s_per_1e4", None),
    ("tree depth", "tree_depth", None),
]
T5_COLUMNS = [
    ("method", "method", None),
    ("mode", "mode", None),
    ("n", "n_targets", None),
    ("iters", "iterations", None),
    ("iters (paper)", None, "iterations"),
    ("best mm", "best_fitness_mm", None),
    ("worst mm", "worst_fitness_mm", None),
    ("worst mm (paper)", None, "worst_fitness_mm"),
    ("avg mm", "avg_fitness_mm", None),
    ("weighted mm", "weighted_fitness_mm", None),
    ("SD mm", "sd_mm", None),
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


def _newest_runs(log_dir: Path, task: str) -> dict[str, Path]:
    """method name -> newest run directory of ``task`` holding a metrics.json."""
    found: dict[str, tuple[float, Path]] = {}
    for metrics in (log_dir / task).glob("**/metrics.json"):
        try:
            row = json.loads(metrics.read_text())["row"]
        except (KeyError, ValueError):
            continue
        key = f"{row['method']} ({row['mode']})"
        stamp = metrics.stat().st_mtime
        if key not in found or stamp > found[key][0]:
            found[key] = (stamp, metrics.parent)
    return {k: v[1] for k, v in sorted(found.items())}


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    return buf.getvalue()


def _arm_figure(robot: Robot, q: torch.Tensor, target: torch.Tensor, title: str):
    """3-D stick figure of the arm at q (n,) [rad] reaching target (3,) [m] (paper Fig. 10/11)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    frames = robot._frames_mat(q.reshape(1, -1).double())
    pts = torch.stack([f[0, :3, 3] for f in frames]).numpy()
    pts = np.vstack([np.zeros(3), pts])
    fig = Figure(figsize=(5.0, 5.0), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(projection="3d")
    ax.plot(pts[:, 0], pts[:, 1], pts[:, 2], "-o", color="tab:blue", lw=3, ms=4, label="arm")
    t = target.double().numpy()
    ax.scatter([t[0]], [t[1]], [t[2]], color="tab:red", s=60, marker="x", label="target")
    reach = robot.reach_m + float(robot.shoulder_m[2].abs())
    for setter in (ax.set_xlim, ax.set_ylim):
        setter(-reach, reach)
    ax.set_zlim(-reach, reach)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.set_title(title, fontsize="small")
    ax.legend(fontsize="small")
    return fig


def _tree_figure(ckpt_dir: Path, robot: Robot):
    """The fitted decision tree's first three layers (paper Fig. 20), or None without one."""
    folder = ckpt_dir / robot.name / "tree"
    if not (folder / "meta.json").is_file():
        return None
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from sklearn.tree import plot_tree

    from ikml.models import load_predictor

    predictor = load_predictor(folder, robot)
    est = getattr(predictor, "estimator", None)
    scaled = bool(getattr(predictor, "normalize_inputs", False))
    est = est.steps[-1][1] if hasattr(est, "steps") else est
    if not hasattr(est, "tree_"):
        return None
    fig = Figure(figsize=(12, 5), layout="constrained")
    FigureCanvasAgg(fig)
    names = ["x (std.)", "y (std.)", "z (std.)"] if scaled else ["x [m]", "y [m]", "z [m]"]
    plot_tree(
        est,
        max_depth=2,
        feature_names=names,
        filled=True,
        fontsize=6,
        ax=fig.add_subplot(),
        impurity=False,
        precision=2,
    )
    fig.suptitle(f"decision tree, first 3 layers (depth {est.get_depth()})")
    return fig


def tuning_table(log_dir: Path) -> dict[str, list[dict[str, Any]]]:
    """Aggregate the section III.A tuning sweeps (``conf/sweep/``) from their multirun jobs.

    Jobs of one multirun that differ only in ``eval.solve_seed`` are the repeated runs of one
    node. Per node, as the paper: the best fitness of the runs (a run's fitness is its mean final
    error over the targets [mm]) and the mean time of the best two runs [s].

    Returns:
        sweep name -> rows ``{params: {key: value}, best_fitness_mm, time_s, runs}``.
    """
    out: dict[str, list[dict[str, Any]]] = {}
    for sweep_dir in sorted((log_dir / "eval" / "multiruns").glob("*")):
        nodes: dict[tuple, dict[str, Any]] = {}
        name = None
        for metrics in sorted(sweep_dir.glob("*/metrics.json")):
            m = json.loads(metrics.read_text())
            if not m.get("tuning"):
                continue
            params = {}
            for o in m.get("overrides", []):
                key, _, value = o.partition("=")
                if key.startswith("+sweep"):
                    name = value
                elif key.startswith("solver.") and key != "eval.solve_seed":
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


def _tuning_figures(log_dir: Path) -> dict[str, Any]:
    """One graph per sweep: time in green, best fitness in blue (log), against the first swept
    parameter; a second swept parameter gives one line per value."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figs = {}
    for name, rows in tuning_table(log_dir).items():
        keys = sorted({k for r in rows for k in r["params"]})
        if not keys:
            continue
        x_key, line_key = keys[0], (keys[1] if len(keys) > 1 else None)
        fig = Figure(figsize=(6.0, 3.4), layout="constrained")
        FigureCanvasAgg(fig)
        ax = fig.add_subplot()
        ax2 = ax.twinx()
        groups: dict[str, list] = {}
        for r in rows:
            groups.setdefault(r["params"].get(line_key, "") if line_key else "", []).append(r)
        for label, grp in sorted(groups.items()):
            grp.sort(key=lambda r: float(r["params"][x_key]))
            x = [float(r["params"][x_key]) for r in grp]
            tag = f" {line_key}={label}" if line_key else ""
            ax.plot(x, [r["time_s"] for r in grp], "-o", color="tab:green", ms=3, alpha=0.8)
            ax2.plot(
                x,
                [r["best_fitness_mm"] for r in grp],
                "-s",
                color="tab:blue",
                ms=3,
                alpha=0.8,
                label=tag.strip() or None,
            )
        ax.set_xlabel(x_key)
        ax.set_ylabel("time [s] (mean of best 2)", color="tab:green")
        ax2.set_ylabel("best fitness [mm] (best of runs)", color="tab:blue")
        ax2.set_yscale("log")
        if line_key:
            ax2.legend(fontsize="x-small")
        ax.set_title(f"tuning: {name}")
        figs[f"tuning: {name}"] = fig
    return figs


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
    rows4 = [_row(T4_COLUMNS, r, PAPER_TABLE4.get(r.get("model", ""), {})) for r in t4]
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
    t5.sort(key=lambda r: (r["mode"] != "per_target", r["method"]))
    rows5 = [
        _row(T5_COLUMNS, r, PAPER_TABLE5.get(_PAPER_ALIASES.get(r["method"], r["method"]), {}))
        for r in t5
    ]
    sections.append(
        ("Table 5: methods on the paper's protocol", *_table([c[0] for c in T5_COLUMNS], rows5))
        if rows5
        else (
            "Table 5",
            "<p>no table5.csv yet: run <code>python -m ikml.eval hybrid=dtnr</code></p>",
            "No table5.csv yet: run `python -m ikml.eval hybrid=dtnr`.\n",
        )
    )

    from ikml.viz.convergence import plot_convergence_grid

    runs = _newest_runs(log_dir, "eval")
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
        figures["convergence"] = _png(plot_convergence_grid(curves))

    solved = None
    for run in runs.values():
        m = json.loads((run / "metrics.json").read_text())
        q = m.get("q")
        if q and any(m["success"]):
            i = m["success"].index(True)
            solved = (m["row"]["method"], torch.tensor(q[i]), torch.tensor(m["targets_m"][i]))
            break
    if solved is not None:
        figures["arm"] = _png(
            _arm_figure(robot, solved[1], solved[2], f"{solved[0]}: a solved target")
        )
    tree = _tree_figure(ckpt_dir, robot)
    if tree is not None:
        figures["tree"] = _png(tree)
    for name, fig in _tuning_figures(log_dir).items():
        figures[name] = _png(fig)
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
