"""Peak memory of a batch solve: plain ``lm`` against the objectives and ``n_solutions``, each
in a fresh process (the high-water mark of its resident set, less that of the same process with
every kernel loaded, before its targets exist: targets, answers and working memory).

    python benchmarks/bench_memory.py --n 100000

The objectives run in chunks of targets (`ikml.solvers.ranked.CHUNK_ROWS` hypotheses at a time),
so past a chunk their memory grows only with the answers they return. Prints a table (MB and
the ratio to plain lm) and writes ``outputs/benchmarks/bench_memory.json``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from _common import write_result

HERE = Path(__file__).resolve().parent

CHILD = r"""
import json, resource, sys
import torch, ikml
n, case = int(sys.argv[1]), sys.argv[2]
robot = ikml.load_robot("iiwa7")
ikml.solve(robot.fk(robot.sample_q(8, torch.Generator().manual_seed(1))), "lm", n_solutions=8,
           objective="manipulability")  # every kernel compiled and loaded first
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
q = robot.sample_q(n, torch.Generator().manual_seed(0))
targets = robot.fk(q)
near = robot.clamp(q + 0.05)
kw = {
    "lm": {},
    "closest": {"objective": "closest", "q_current": near},
    "manipulability": {"objective": "manipulability"},
    "n_solutions=8": {"n_solutions": 8},
}[case]
res = ikml.solve(targets, "lm", **kw)
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"extra_mb": (peak - before) / 1024, "peak_mb": peak / 1024,
                  "success": float(res.success.double().mean()), "time_s": res.time_s}))
"""

CASES = ("lm", "closest", "manipulability", "n_solutions=8")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=100_000, help="targets per solve")
    parser.add_argument("--cases", nargs="*", default=list(CASES))
    args = parser.parse_args()
    rows = {}
    for case in args.cases:
        out = subprocess.run([sys.executable, "-c", CHILD, str(args.n), case],
                             capture_output=True, text=True, check=True)  # fmt: skip
        rows[case] = json.loads(out.stdout.strip().splitlines()[-1])
    base = rows.get("lm", {}).get("extra_mb")
    print(f"{'case':16s} {'extra MB':>9s} {'peak MB':>8s} {'x lm':>6s} {'success':>8s} {'s':>7s}")
    for case, r in rows.items():
        ratio = r["extra_mb"] / base if base else float("nan")
        r["ratio_to_lm"] = ratio
        print(f"{case:16s} {r['extra_mb']:9.1f} {r['peak_mb']:8.1f} {ratio:6.2f} "
              f"{r['success']:8.4f} {r['time_s']:7.2f}")  # fmt: skip
    out_dir = HERE.parent / "outputs" / "benchmarks"
    out_dir.mkdir(parents=True, exist_ok=True)
    write_result(out_dir / "bench_memory.json", {"n": args.n, "rows": rows})


if __name__ == "__main__":
    main()
