"""The one-protocol refactor against the code before it, side by side: per-call latency of
`ikml.IK` and `Solver.solve` on one target, and batch throughput, each case timed in turn in a
process of each tree, quiet and with a core hog.

    python benchmarks/bench_protocol.py --baseline-src /path/to/old/checkout/src

Prints a table of medians and the ratio new / baseline (< 1: faster), writes JSON to
``outputs/benchmarks/bench_protocol.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

from _common import core_hog, write_result

HERE = Path(__file__).resolve().parent
NEW_SRC = HERE.parent / "src"

# run in a child process with one tree on sys.path: prints {case: seconds per call}
CHILD = r"""
import json, sys, time
import numpy as np, torch
import ikml
IKProblem = ikml.IKProblem
from ikml.solvers import NewtonRaphson, Pipeline, PredictorSolver
from ikml.models.base import TrainData
from ikml.models.sklearn import SklearnPredictor
from sklearn.tree import DecisionTreeRegressor

reps, batch = int(sys.argv[1]), int(sys.argv[2])
torch.set_num_threads(1)
robot = ikml.load_robot("iiwa7")
g = torch.Generator().manual_seed(0)
q = robot.sample_q(4000, g)
pos = robot.fk(q)
tree = SklearnPredictor(DecisionTreeRegressor(random_state=0, min_samples_leaf=2), name="t")
tree.fit(TrainData(pos[:3500], q[:3500], pos[3500:], q[3500:]), robot=robot)
dtnr = Pipeline([PredictorSolver(tree, name="tree"), NewtonRaphson()], name="dtnr")
lm = ikml.get_solver("lm")
targets_p = robot.fk(robot.sample_q(reps, g)).numpy()
targets_T = robot.fk_pose(robot.sample_q(reps, g)).numpy()
ik_lm, ik_dt = ikml.IK("lm"), ikml.IK(dtnr)

def per_call(fn, rows):
    for r in rows[:50]:
        fn(r)  # warm: compile, caches
    times = []
    for r in rows:
        t0 = time.perf_counter(); fn(r); times.append(time.perf_counter() - t0)
    return float(np.median(times))

out = {
    "IK lm position B=1": per_call(lambda t: ik_lm(t[None]), targets_p),
    "IK lm pose B=1": per_call(lambda t: ik_lm(t[None]), targets_T),
    "IK tree+nr position B=1": per_call(lambda t: ik_dt(t[None]), targets_p),
    "solve lm position B=1": per_call(
        lambda t: lm.solve(IKProblem(robot, torch.from_numpy(t[None]))), targets_p),
    "solve tree+nr position B=1": per_call(
        lambda t: dtnr.solve(IKProblem(robot, torch.from_numpy(t[None]))), targets_p),
}
big_p = robot.fk(robot.sample_q(batch, g))
big_T = robot.fk_pose(robot.sample_q(batch, g))
for name, t in (("position", big_p), ("pose", big_T)):
    lm.solve(IKProblem(robot, t[:100]))
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        lm.solve(IKProblem(robot, t))
        times.append(time.perf_counter() - t0)
    out[f"solve lm {name} B={batch} (per target)"] = float(np.median(times)) / batch
print(json.dumps(out))
"""


def run_child(src: Path, reps: int, batch: int) -> dict[str, float]:
    env = dict(os.environ, PYTHONPATH=str(src), IKML_NUM_THREADS="1")
    res = subprocess.run([sys.executable, "-c", CHILD, str(reps), str(batch)], env=env,
                         capture_output=True, text=True, check=True)  # fmt: skip
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline-src", type=Path, required=True)
    parser.add_argument("--rounds", type=int, default=3, help="alternations of the two trees")
    parser.add_argument("--reps", type=int, default=1500, help="single-target calls per case")
    parser.add_argument("--batch", type=int, default=10000)
    args = parser.parse_args()
    table = {}
    for hog in (False, True):
        runs: dict[str, dict[str, list[float]]] = {"baseline": {}, "new": {}}
        with core_hog(hog):
            for _ in range(args.rounds):
                for label, src in (("baseline", args.baseline_src), ("new", NEW_SRC)):
                    for case, sec in run_child(src, args.reps, args.batch).items():
                        runs[label].setdefault(case, []).append(sec)
        mode = "hog" if hog else "quiet"
        print(f"\n{mode}: median of {args.rounds} alternating runs, 1 thread")
        print(f"{'case':42s} {'baseline µs':>12s} {'new µs':>10s} {'new/base':>9s}")
        for case in runs["new"]:
            base = sorted(runs["baseline"][case])[len(runs["baseline"][case]) // 2]
            new = sorted(runs["new"][case])[len(runs["new"][case]) // 2]
            table[f"{mode}: {case}"] = {"baseline_s": base, "new_s": new, "ratio": new / base}
            print(f"{case:42s} {base * 1e6:12.2f} {new * 1e6:10.2f} {new / base:9.3f}")
    out = HERE.parent / "outputs" / "benchmarks"
    out.mkdir(parents=True, exist_ok=True)
    write_result(out / "bench_protocol.json", {"rows": table})


if __name__ == "__main__":
    main()
