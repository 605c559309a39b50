"""FK throughput and dataset-generation cost (issue 2's benchmark; not a test).

FK of 10^6 joint vectors of the paper's iiwa7, positions only, in float64 and float32:
  - ikml fast path (`Robot.fk_unchecked`),
  - pytorch-kinematics `SerialChain.forward_kinematics` (the chain the Robot is built from),
  - a plain numpy standard-DH implementation, vectorised over the batch.
Then the full `data=paper` generation (2,097,152 rows) in a fresh subprocess: wall time inside the
process and of the whole CLI, and the peak resident memory (ru_maxrss of the child).

    python benchmarks/bench_fk.py [--n 1000000] [--repeats 3] [--threads 2] [--skip-dataset]

Prints a table and writes JSON (default outputs/benchmarks/bench_fk.json).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from _common import write_result

from ikml.registry import robot_config
from ikml.robot import load_robot


def dh_table(name: str = "iiwa7") -> dict[str, np.ndarray]:
    """The robot config's DH table (conf/robot/<name>.yaml) in metres and radians: the numpy
    oracle below shares the table with ikml, not the code that builds the chain from it."""
    cfg = robot_config(name)
    return {
        "alpha": np.deg2rad(np.asarray(cfg.alpha_deg, dtype=np.float64)),
        "a": np.asarray(cfg.a_mm, dtype=np.float64) / 1000.0,
        "d": np.asarray(cfg.d_mm, dtype=np.float64) / 1000.0,
    }


def numpy_dh_fk(q: np.ndarray, dh: dict[str, np.ndarray]) -> np.ndarray:
    """q (N, n) -> (N, 3): T_i = Rz(θ) Tz(d) Tx(a) Rx(α), batched 4x4 products in q's dtype."""
    dtype = q.dtype
    t = np.broadcast_to(np.eye(4, dtype=dtype), (q.shape[0], 4, 4))
    for i in range(q.shape[1]):
        ct, st = np.cos(q[:, i]), np.sin(q[:, i])
        ca, sa = dtype.type(np.cos(dh["alpha"][i])), dtype.type(np.sin(dh["alpha"][i]))
        a, d = dtype.type(dh["a"][i]), dtype.type(dh["d"][i])
        a_i = np.zeros((q.shape[0], 4, 4), dtype=dtype)
        a_i[:, 0, 0], a_i[:, 0, 1], a_i[:, 0, 2], a_i[:, 0, 3] = ct, -st * ca, st * sa, a * ct
        a_i[:, 1, 0], a_i[:, 1, 1], a_i[:, 1, 2], a_i[:, 1, 3] = st, ct * ca, -ct * sa, a * st
        a_i[:, 2, 1], a_i[:, 2, 2], a_i[:, 2, 3] = sa, ca, d
        a_i[:, 3, 3] = 1
        t = t @ a_i
    return t[:, :3, 3]


def _best_time(fn, repeats: int) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def bench_fk(n: int, repeats: int, pk_repeats: int) -> list[dict]:
    robot = load_robot("iiwa7")
    dh = dh_table("iiwa7")
    q64 = robot.sample_q(n, torch.Generator().manual_seed(0))
    ref = robot.fk_pk(q64[:2000])[:, :3, 3]
    rows = []
    for dtype in (torch.float64, torch.float32):
        q = q64.to(dtype)
        qn = q.numpy()
        chain = robot.chain.to(dtype=dtype, device="cpu")
        methods = {
            "ikml fast path": (lambda q=q: robot.fk_unchecked(q), repeats),
            "pytorch-kinematics": (
                lambda q=q, c=chain: c.forward_kinematics(q).get_matrix()[:, :3, 3],
                pk_repeats,
            ),
            "numpy DH": (
                lambda qn=qn: torch.from_numpy(numpy_dh_fk(qn, dh)),
                max(1, repeats - 1),
            ),
        }
        # warm-up (allocator, kernel dispatch, first GEMM of each shape); pk on a slice: it is slow
        robot.fk_unchecked(q)
        chain.forward_kinematics(q[:20_000])
        for name, (fn, reps) in methods.items():
            seconds, out = _best_time(fn, reps)
            err_m = float(torch.linalg.norm(out[:2000].double() - ref, dim=-1).max())
            rows.append(
                {
                    "method": name,
                    "dtype": str(dtype).removeprefix("torch."),
                    "n": n,
                    "time_s": seconds,
                    "mfk_per_s": n / seconds / 1e6,
                    "max_err_vs_pk64_m": err_m,
                    "repeats": reps,
                }
            )
    for row in rows:
        pk_row = next(
            r for r in rows if r["dtype"] == row["dtype"] and r["method"] == "pytorch-kinematics"
        )
        row["speedup_vs_pk"] = pk_row["time_s"] / row["time_s"]
    return rows


# Peak memory is read from /proc/self/status (VmHWM, the high-water mark of the process's own
# address space): a child's ru_maxrss inherits the parent's high-water mark across fork + exec on
# Linux, so after the FK benchmark it would report the parent's gigabytes.
_PEAK = """
def _peak_gib():
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 2**20
    except OSError:
        pass
    return float("nan")
"""

_CHILD = (
    _PEAK
    + """
import json, sys, time
t0 = time.perf_counter()
from ikml.data import prepare_dataset
from ikml.files import write_json_atomic
from ikml.registry import robot_config
from ikml.robot import load_robot
import_s = time.perf_counter() - t0
robot = load_robot("iiwa7")
cfg = dict(name="paper", grid_per_joint=8, noise_rad=0.1, test_fraction=0.25, seed=0)
t0 = time.perf_counter()
ds, generated = prepare_dataset(robot, cfg, sys.argv[1], force=True, progress=False)
print(json.dumps({"generate_and_write_s": time.perf_counter() - t0, "import_s": import_s,
                  "rows": ds.n_train + ds.n_test, "generated": generated,
                  "make_dataset_s": ds.meta["generation_s"],
                  "fk_check_max_dev_m": ds.meta["fk"]["check_vs_pytorch_kinematics"]["max_dev_m"],
                  "peak_rss_gib": _peak_gib()}))
"""
)


_CLI = (
    _PEAK
    + """
import atexit, json, runpy, sys
atexit.register(lambda: print(json.dumps({"peak_rss_gib": _peak_gib()}), file=sys.stderr))
sys.argv = ["ikml.generate", *sys.argv[1:]]
runpy.run_module("ikml.generate", run_name="__main__")
"""
)


def bench_dataset(threads: int | None) -> dict:
    env = dict(os.environ)
    if threads:
        env["OMP_NUM_THREADS"] = str(threads)
    with tempfile.TemporaryDirectory() as tmp:
        proc = subprocess.run(
            [sys.executable, "-c", _CHILD, tmp], capture_output=True, text=True, env=env, check=True
        )
        out = json.loads(proc.stdout.strip().splitlines()[-1])
        t0 = time.perf_counter()
        proc = subprocess.run(
            [
                sys.executable,
                "-c",
                _CLI,
                "data=paper",
                "force=true",
                "figures=false",
                f"paths.root_dir={tmp}",
            ],
            capture_output=True,
            text=True,
            env=env,
            check=True,
            cwd=tmp,
        )
        out["cli_wall_s"] = time.perf_counter() - t0
        out["cli_peak_rss_gib"] = json.loads(proc.stderr.strip().splitlines()[-1])["peak_rss_gib"]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=1_000_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--pk-repeats", type=int, default=1)
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    parser.add_argument("--skip-dataset", action="store_true")
    parser.add_argument("--out", type=Path, default=Path("outputs/benchmarks/bench_fk.json"))
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    load_before = os.getloadavg()

    dataset = None
    if not args.skip_dataset:  # first, while this process is still small
        dataset = bench_dataset(args.threads)
        print(
            f"data=paper ({dataset['rows']:,} rows): generate + write "
            f"{dataset['generate_and_write_s']:.2f} s (grid + noise + FK + check "
            f"{dataset['make_dataset_s']:.2f} s; imports {dataset['import_s']:.1f} s not counted), "
            f"peak RSS {dataset['peak_rss_gib']:.2f} GiB\n"
            f"full CLI `python -m ikml.generate data=paper force=true figures=false`: "
            f"{dataset['cli_wall_s']:.2f} s wall, peak RSS {dataset['cli_peak_rss_gib']:.2f} GiB; "
            f"fk check {dataset['fk_check_max_dev_m']:.1e} m\n"
        )

    rows = bench_fk(args.n, args.repeats, args.pk_repeats)
    print(
        f"FK of {args.n:,} iiwa7 configurations (positions), best of repeats, "
        f"{torch.get_num_threads()} torch threads"
    )
    print(
        f"{'method':<20} {'dtype':<8} {'time [s]':>9} {'M FK/s':>8} {'x pk':>7} "
        f"{'max err vs pk64 [m]':>20}"
    )
    for r in rows:
        print(
            f"{r['method']:<20} {r['dtype']:<8} {r['time_s']:>9.3f} {r['mfk_per_s']:>8.2f} "
            f"{r['speedup_vs_pk']:>7.1f} {r['max_err_vs_pk64_m']:>20.2e}"
        )
    load_after = os.getloadavg()
    print(f"load average (1, 5, 15 min) before {load_before}, after {load_after}")
    result = {
        "benchmark": "bench_fk",
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(),
            "load_avg_before": load_before,
            "load_avg_after": load_after,
        },
        "fk": rows,
        "dataset": dataset,
        "created_unix": time.time(),
    }
    write_result(args.out, result)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
