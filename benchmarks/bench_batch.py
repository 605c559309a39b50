"""The batch stage on 10^6 targets against one `solve` call on the same data, in one run.

Every row runs in a fresh process, so its peak memory is its own: the anchor loads all targets
and makes one ``solver.solve`` call; ``ikml.batch`` reads the same ``.npy`` chunk by chunk, writes
each chunk, assembles the outputs and summarises (all of that is inside its time). Ray rows start
a local Ray with 2 workers (startup included) and are compared with the local run's outputs.
Throughput ratios are against the anchor's solve call; memory is peak RSS above the process's
RSS after imports and a warm-up solve (a Ray row: the driver only).

    python benchmarks/bench_batch.py [--n 1000000] [--method lm] [--threads 1] [--burn]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _common import core_hog, write_result


def _peak_rss_mb() -> float:
    """This process's peak resident memory. Not ru_maxrss: Linux carries the parent's peak into
    it across fork + exec, VmHWM starts afresh with the new program."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _current_rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _worker(args) -> dict:
    """One measurement in this (fresh) process; prints its JSON row."""
    import torch

    import ikml
    from ikml.problem import IKProblem

    if args.threads:
        torch.set_num_threads(args.threads)
    robot = ikml.load_robot("iiwa7")
    warm = ikml.sample_reachable(robot, 2000, torch.Generator().manual_seed(1))[0]
    if args.worker == "single":
        solver = ikml.get_solver(args.method)
        solver.solve(IKProblem(robot, warm), generator=torch.Generator().manual_seed(0))
        base = _current_rss_mb()
        start_all = time.perf_counter()
        targets = torch.from_numpy(np.load(args.input))
        start = time.perf_counter()
        res = solver.solve(IKProblem(robot, targets), generator=torch.Generator().manual_seed(0))
        solve_s = time.perf_counter() - start
        q = res.q.numpy()  # what a script would then save
        np.save(Path(args.output) / "q.npy", q)
        return {
            "time_s": solve_s,
            "time_with_io_s": time.perf_counter() - start_all,
            "success_rate": res.success_rate,
            "base_rss_mb": base,
            "peak_rss_mb": _peak_rss_mb(),
            "n": int(targets.shape[0]),
        }
    from hydra import compose, initialize_config_dir

    from ikml.batch import run_batch
    from ikml.registry import conf_dir

    overrides = [
        f"batch.input={args.input}",
        f"batch.output={args.output}",
        f"solver={args.method}",
        f"batch.chunk_size={args.chunk}",
        "batch.progress=false",
        "batch.overwrite=true",
    ]
    if args.worker == "ray":
        overrides += ["engine=ray", "engine.num_workers=2"]
    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        cfg = compose("batch", overrides=overrides)
    solver = ikml.get_solver(args.method)
    solver.solve(IKProblem(robot, warm), generator=torch.Generator().manual_seed(0))
    base = _current_rss_mb()
    start = time.perf_counter()
    summary = run_batch(cfg)
    return {
        "time_s": time.perf_counter() - start,
        "time_with_io_s": time.perf_counter() - start,
        "success_rate": summary["success_rate"],
        "base_rss_mb": base,
        "peak_rss_mb": _peak_rss_mb(),
        "n": summary["n_targets"],
        "solve_time_s": summary["solve_time_s"],
    }


def _measure(kind: str, args, input_path: Path, out_dir: Path, chunk: int = 0) -> dict:
    cmd = [
        sys.executable,
        __file__,
        "--worker",
        kind,
        "--input",
        str(input_path),
        "--output",
        str(out_dir),
        "--method",
        args.method,
        "--chunk",
        str(chunk),
    ]
    if args.threads:
        cmd += ["--threads", str(args.threads)]
    out_dir.mkdir(parents=True, exist_ok=True)
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"{kind} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _run_table(args, tmp: Path, label: str) -> list[dict]:
    input_path = tmp / "targets.npy"
    rows = []
    configs = [("single", 0), ("batch", 65536), ("batch", 16384), ("batch", 262144)]
    if not args.skip_ray:
        configs.append(("ray", 65536))
    for rep in range(args.repeats):
        for kind, chunk in configs:
            name = "solve (anchor)" if kind == "single" else f"{kind} chunk={chunk}"
            out = tmp / f"{label}-{kind}-{chunk}"
            row = _measure(kind, args, input_path, out, chunk)
            row.update(
                {
                    "config": name,
                    "kind": kind,
                    "chunk": chunk,
                    "repeat": rep,
                    "load": label,
                    "out": str(out),
                }
            )
            rows.append(row)
            print(
                f"  [{label}] {name:<20} {row['time_s']:7.2f} s  peak "
                f"{row['peak_rss_mb'] - row['base_rss_mb']:7.0f} MB above base",
                flush=True,
            )
    return rows


def _best(rows: list[dict]) -> list[dict]:
    best: dict[str, dict] = {}
    for r in rows:
        if r["config"] not in best or r["time_s"] < best[r["config"]]["time_s"]:
            best[r["config"]] = r
    return list(best.values())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=1_000_000)
    parser.add_argument("--method", default="lm")
    parser.add_argument("--threads", type=int, default=None, help="torch threads per process")
    parser.add_argument("--repeats", type=int, default=2, help="best of, interleaved")
    parser.add_argument("--burn", action="store_true", help="also run with a core burner")
    parser.add_argument("--skip-ray", action="store_true")
    parser.add_argument("--out", default="outputs/benchmarks/bench_batch.json")
    parser.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--input", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--output", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--chunk", type=int, default=65536, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(_worker(args)))
        return

    import torch

    import ikml

    robot = ikml.load_robot("iiwa7")
    with tempfile.TemporaryDirectory(prefix="bench_batch_") as tmp_s:
        tmp = Path(tmp_s)
        # not seed 0: the solver draws its own seeds from a seed-0 generator
        targets = ikml.sample_reachable(robot, args.n, torch.Generator().manual_seed(2024))[0]
        np.save(tmp / "targets.npy", np.ascontiguousarray(targets.numpy()))
        del targets
        print(f"{args.n:,} reachable targets, method {args.method}, threads {args.threads}")
        rows = _run_table(args, tmp, "idle")
        if args.burn:
            with core_hog():
                rows += _run_table(args, tmp, "burn")
        identical = {}
        for load in {r["load"] for r in rows}:
            ray_rows = [r for r in rows if r["kind"] == "ray" and r["load"] == load]
            local = next(
                r for r in rows if r["config"] == "batch chunk=65536" and r["load"] == load
            )
            for rr in ray_rows:
                identical[f"{load}/{rr['repeat']}"] = all(
                    np.array_equal(
                        np.load(Path(rr["out"]) / f"{k}.npy"),
                        np.load(Path(local["out"]) / f"{k}.npy"),
                    )
                    for k in ("q", "err_mm", "success", "iterations")
                )

    table = []
    for load in ("idle", "burn"):
        best = _best([r for r in rows if r["load"] == load])
        if not best:
            continue
        anchor = next(r for r in best if r["kind"] == "single")
        for r in best:
            r["ratio_vs_solve"] = anchor["time_s"] / r["time_s"]
            r["targets_per_s"] = r["n"] / r["time_s"]
            r["mem_above_base_mb"] = r["peak_rss_mb"] - r["base_rss_mb"]
            table.append(r)
    head = (
        f"{'load':<5} {'config':<20} {'time_s':>8} {'targets/s':>10} {'vs solve':>9} "
        f"{'peak-base MB':>13} {'success':>8}"
    )
    print()
    print(head)
    print("-" * len(head))
    for r in table:
        print(
            f"{r['load']:<5} {r['config']:<20} {r['time_s']:8.2f} {r['targets_per_s']:10,.0f} "
            f"{r['ratio_vs_solve']:9.3f} {r['mem_above_base_mb']:13.0f} "
            f"{r['success_rate']:8.4f}"
        )
    print(f"\nray outputs identical to the local run: {identical or 'not run'}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "n": args.n,
        "method": args.method,
        "threads": args.threads,
        "repeats": args.repeats,
        "cpu_count": os.cpu_count(),
        "loadavg_at_end": os.getloadavg(),
        "ray_identical": identical,
    }
    write_result(out, {"meta": meta, "rows": table, "all_rows": rows})
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
