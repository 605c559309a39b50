"""Table 4 reproduction: train every learned predictor on the paper data, compare with the paper.

Each model trains in its own process through the real entry point (``python -m ikml.train``), so
its peak memory is its own. The table adds the mean-prediction baseline (the constant mean joint
vector of the training split) on the same fitness targets.

    python benchmarks/bench_models.py                                 # all models, data=paper
    python benchmarks/bench_models.py --models tree knn --data tiny
    python benchmarks/bench_models.py --collect-only                  # re-read checkpoints
    python benchmarks/bench_models.py --models ffnn --override model.max_epochs=5

Writes ``outputs/benchmarks/bench_models.json`` (``--out``) and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from _common import write_result

from ikml.tables.paper import paper_table4_row
from ikml.tables.table4 import TABLE4_COLUMNS

_BOOKKEEPING = {"robot", "model", "kind", "tree_depth", "epochs", "n_fitness_targets",
                "dataset_id", "checkpoint", "updated_utc", "outside_limits_rate"}  # fmt: skip
# Table 4's metric columns
COLUMNS = [c for c in TABLE4_COLUMNS if c not in _BOOKKEEPING]


def run_model(model: str, root: Path, data: str, overrides: list[str], threads: int) -> float:
    cmd = [
        sys.executable,
        "-m",
        "ikml.train",
        f"model={model}",
        f"data={data}",
        f"paths.root_dir={root}",
        f"torch_threads={threads}",
        "trainer.enable_progress_bar=false",
        *overrides,
    ]
    print("$", " ".join(cmd), flush=True)
    start = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=root)
    return time.perf_counter() - start


def mean_baseline(root: Path, data: str, n_targets: int, seed: int) -> dict[str, float]:
    from omegaconf import OmegaConf

    from ikml.data import ensure_dataset
    from ikml.registry import config_file
    from ikml.robot import load_robot
    from ikml.tables.table4 import fitness_mm, fitness_targets, regression_metrics

    robot = load_robot("iiwa7")
    ds = ensure_dataset(robot, OmegaConf.load(config_file("data", data)), root / "datasets")
    q_mean = ds.q_train.mean(dim=0)
    out = regression_metrics(q_mean.expand_as(ds.q_test), ds.q_test)
    targets = fitness_targets(robot, n_targets, seed)
    out.update(fitness_mm(robot, q_mean.expand(n_targets, -1), targets))
    return out


def fmt(v) -> str:
    if v is None or v == "":
        return "—"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--models", nargs="+", default=["linear", "poly", "tree", "knn", "ffnn"])
    ap.add_argument("--data", default="paper")
    ap.add_argument("--root", type=Path, default=Path(os.environ.get("IKML_ROOT", ".")))
    ap.add_argument("--override", action="append", default=[], help="extra Hydra override")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--collect-only", action="store_true", help="do not train, read meta.json")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    root = args.root.resolve()

    results: dict[str, dict] = {}
    for model in args.models:
        wall_s = (
            None
            if args.collect_only
            else run_model(model, root, args.data, args.override, args.threads)
        )
        meta = json.loads((root / "checkpoints" / "iiwa7" / model / "meta.json").read_text())
        row = {k: meta["metrics"].get(k) for k in COLUMNS}
        row.update(
            tree_depth=meta["fit"].get("tree_depth"),
            epochs=meta["fit"].get("epochs"),
            dataset_id=meta["dataset_id"],
            wall_s=wall_s,
            n_fitness_targets=meta["fitness"]["n_targets"],
        )
        results[model] = row
    first = next(iter(results.values()))
    fit_seed = json.loads(
        (root / "checkpoints" / "iiwa7" / args.models[0] / "meta.json").read_text()
    )["fitness"]["seed"]
    results["mean (baseline)"] = mean_baseline(
        root, args.data, first["n_fitness_targets"], fit_seed
    )

    head = [
        "model",
        "r2",
        "|r2|",
        "r2 angle",
        "MSE rad²",
        "fit mean mm",
        "fit p50 mm",
        "fit p95 mm",
        "train s",
        "infer s/1e4",
        "peak RSS MB",
        "depth/epochs",
        "paper r2",
        "paper MSE",
        "paper fit mm",
    ]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for model, r in results.items():
        p = paper_table4_row(model)
        cells = [
            model,
            *(fmt(r.get(k)) for k in COLUMNS),
            fmt(r.get("tree_depth") or r.get("epochs")),
            fmt(p.get("r2")),
            fmt(p.get("mse_rad2")),
            fmt(p.get("fitness_mm")),
        ]
        print("| " + " | ".join(cells) + " |")
    out = args.out or root / "outputs" / "benchmarks" / "bench_models.json"
    paper = {m: paper_table4_row(m) for m in results if paper_table4_row(m)}
    write_result(out, {"data": args.data, "results": results, "paper": paper})
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
