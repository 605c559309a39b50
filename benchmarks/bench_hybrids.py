"""Learned seeds + Newton vs random seeds + Newton, on the same reachable targets in one run.

For every predictor with a checkpoint: its seed error, the Newton iterations it needs (single
round, no restarts), the success with and without restarts, the per-target latency (each target
solved alone, as the paper's protocol) and the batched throughput.

    python benchmarks/bench_hybrids.py --root /path/with/checkpoints [--n 10000] [--threads 1]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from _common import write_result

import ikml
from ikml.problem import IKProblem
from ikml.solvers import NewtonRaphson, Pipeline
from ikml.solvers.predictor import PredictorSolver


class _Fixed:
    """A 'predictor' stage that returns the given seeds: the random-seed baseline."""

    name = "random"

    def __init__(self, q):
        self.q = q

    def solve(self, problem, seeds=None, *, generator=None):
        return problem.result(self.q[: problem.batch_size])


def _latency_ms(solver, robot, targets, n: int) -> float:
    probs = [IKProblem(robot, targets[i : i + 1]) for i in range(n)]
    for p in probs[:5]:
        solver.solve(p, generator=torch.Generator().manual_seed(0))
    start = time.perf_counter()
    for i, p in enumerate(probs):
        solver.solve(p, generator=torch.Generator().manual_seed(i))
    return (time.perf_counter() - start) / n * 1000


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", default=".", help="holds checkpoints/<robot>/<model>/")
    parser.add_argument("--n", type=int, default=10_000, help="targets for the batched runs")
    parser.add_argument("--n-latency", type=int, default=300)
    parser.add_argument("--models", default="tree,knn,ffnn_fk,ffnn,linear,poly")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--out", default="outputs/benchmarks/bench_hybrids.json")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    robot = ikml.load_robot("iiwa7")
    gen = torch.Generator().manual_seed(0)
    q_true = robot.sample_q(args.n, gen)
    targets = robot.fk(q_true)
    random_q = robot.sample_q(args.n, gen)
    single, full = NewtonRaphson(retries=[]), NewtonRaphson()

    seeds = {"random": _Fixed(random_q)}
    for model in args.models.split(","):
        folder = Path(args.root) / "checkpoints" / robot.name / model
        if (folder / "meta.json").is_file():
            seeds[model] = PredictorSolver(folder, name=model)
    rows = []
    for name, stage in seeds.items():
        problem = IKProblem(robot, targets)
        seed = stage.solve(problem)
        one = single.solve(problem, seed.q, generator=torch.Generator().manual_seed(1))
        start = time.perf_counter()
        res = Pipeline([stage, full], name=f"{name}+nr").solve(
            problem, generator=torch.Generator().manual_seed(1)
        )
        batch_s = time.perf_counter() - start
        latency = _latency_ms(Pipeline([stage, full]), robot, targets, args.n_latency)
        rows.append(
            {
                "seed": name,
                "seed_err_mm_mean": float(seed.err_mm.mean()),
                "nr_iterations_single": float(one.iterations.double().mean()),
                "success_single": one.success_rate,
                "success_restarts": res.success_rate,
                "iterations_restarts": float(res.iterations.double().mean()),
                "batch_targets_per_s": args.n / batch_s,
                "latency_ms": latency,
            }
        )
        r = rows[-1]
        print(
            f"{name:8s} seed {r['seed_err_mm_mean']:8.1f} mm, NR iterations "
            f"{r['nr_iterations_single']:5.2f}, {latency:6.3f} ms/target",
            flush=True,
        )
    base = rows[0]["nr_iterations_single"]
    print(
        f"\n{'seed':8s} {'seed mm':>9s} {'NR iters':>9s} {'x fewer':>8s} {'single':>7s} "
        f"{'restarts':>9s} {'targets/s':>10s} {'ms/target':>10s}"
    )
    for r in rows:
        print(
            f"{r['seed']:8s} {r['seed_err_mm_mean']:9.1f} {r['nr_iterations_single']:9.2f} "
            f"{base / r['nr_iterations_single']:8.2f} {r['success_single']:7.4f} "
            f"{r['success_restarts']:9.4f} {r['batch_targets_per_s']:10.0f} "
            f"{r['latency_ms']:10.3f}"
        )
    out = Path(args.out)
    write_result(out, {"n": args.n, "threads": torch.get_num_threads(), "rows": rows})
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
