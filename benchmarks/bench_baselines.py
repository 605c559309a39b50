"""Classical baselines, Table-5 style, and the batched-vs-reference cross-check (issue 6).

1. Every baseline (nm, cobyla, ccd, sa, ga, de, pso, qpso, afsa, configs as shipped) solves the
   same targets (reachable by default: FK of joint vectors uniform within the limits; or
   ``--targets sphere``, the paper's uniform-in-the-workspace-sphere points, some unreachable).
   The batched methods run all targets in one call: their time per target is the call's time / B.
   Per-target latency (best / worst / mean) comes from one-target calls on the first
   ``--n-latency`` targets. Fitness = position error [mm]; success = < 1 mm within the limits.
2. Cross-check of each batched method against a per-target reference of the same algorithm at
   the same budget (same population, same maximum generations, both stopping at 1 mm) on the
   first ``--n-ref`` targets: scipy ``differential_evolution`` (best1bin, deferred updating, no
   polish) for DE; scikit-opt PSO / GA / SAFast / AFSA (the library the paper appears to have
   used; installed only for this benchmark, skipped when missing); plain per-target numpy loops
   for QPSO and CCD, written here. All references use the same float64 numpy FK.

    python benchmarks/bench_baselines.py [--n 100] [--n-ref 20] [--n-latency 10] [--threads 1]

Prints the tables and writes JSON (default outputs/benchmarks/bench_baselines.json).
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch
from _common import write_result

import ikml
from ikml.kernels.chain import position_error_m
from ikml.problem import IKProblem
from ikml.tables.paper import paper_table5_row
from ikml.tables.table5 import table5_row

METHODS = ["nm", "cobyla", "ccd", "sa", "ga", "de", "pso", "qpso", "afsa"]


class _Solved(Exception):
    pass


class Objective:
    """Position error [mm] of one target for the references: counts evaluations, keeps the best
    (of the clipped joint vector) and raises _Solved below the tolerance (as ikml stops)."""

    def __init__(self, chain, factors, target, lo, hi, tol_mm=1.0):
        self.chain, self.target, self.lo, self.hi, self.tol_mm = chain, target, lo, hi, tol_mm
        self.factors = factors  # P_0 and Mc, Ms, M0 as numpy, for the CCD reference's frames
        self.n_evals, self.best_f, self.best_x = 0, math.inf, None

    def __call__(self, x):
        x = np.clip(np.asarray(x, dtype=np.float64), self.lo, self.hi)
        f = 1000.0 * position_error_m(x, self.target, *self.chain)  # ikml's compiled objective
        self.n_evals += 1
        if f < self.best_f:
            self.best_f, self.best_x = f, x.copy()
        if f < self.tol_mm:
            raise _Solved
        return f


# ---------------------------------------------------------------------- references
def ref_de(obj, cfg, rng):
    from scipy.optimize import differential_evolution

    init = obj.lo + rng.random((cfg.pop_size, 7)) * (obj.hi - obj.lo)
    differential_evolution(
        obj,
        list(zip(obj.lo, obj.hi)),
        strategy="best1bin",
        maxiter=cfg.max_iters,
        init=init,
        mutation=tuple(cfg.mutation),
        recombination=cfg.recombination,
        tol=0.0,
        atol=0.0,
        polish=False,
        updating="deferred",
        rng=rng,
    )


def ref_pso(obj, cfg, rng):
    from sko.PSO import PSO

    PSO(
        obj,
        n_dim=7,
        pop=cfg.pop_size,
        max_iter=cfg.max_iters,
        lb=obj.lo,
        ub=obj.hi,
        w=cfg.w,
        c1=cfg.c1,
        c2=cfg.c2,
    ).run()


def ref_ga(obj, cfg, rng):
    from sko.GA import GA

    GA(
        obj,
        n_dim=7,
        size_pop=cfg.pop_size,
        max_iter=cfg.max_iters,
        prob_mut=cfg.mutation_rate,
        lb=obj.lo,
        ub=obj.hi,
        precision=1e-7,
    ).run()


def ref_sa(obj, cfg, rng):
    from sko.SA import SAFast

    x0 = obj.lo + rng.random(7) * (obj.hi - obj.lo)
    SAFast(
        obj,
        x0,
        T_max=cfg.t_max,
        T_min=cfg.t_min,
        L=cfg.pop_size * cfg.chain_length,
        max_stay_counter=cfg.max_stay_counter,
        lb=obj.lo,
        ub=obj.hi,
    ).run()


def ref_afsa(obj, cfg, rng):
    from sko.AFSA import AFSA

    fish = AFSA(
        obj,
        n_dim=7,
        size_pop=cfg.pop_size,
        max_iter=cfg.max_iters,
        max_try_num=cfg.max_try_num,
        step=cfg.step,
        visual=cfg.visual,
        q=cfg.q,
        delta=cfg.delta,
    )
    fish.run()


def ref_qpso(obj, cfg, rng):
    """Sun et al.'s QPSO, one particle at a time (the textbook loop)."""
    p, n, lo, hi = cfg.pop_size, 7, obj.lo, obj.hi
    x = lo + rng.random((p, n)) * (hi - lo)
    pbest = x.copy()
    pbest_f = np.array([obj(xi) for xi in x])
    g = pbest[pbest_f.argmin()].copy()
    for it in range(cfg.max_iters):
        beta = cfg.beta_start - (cfg.beta_start - cfg.beta_end) * it / cfg.max_iters
        mbest = pbest.mean(axis=0)
        for i in range(p):
            phi, u, s = rng.random(n), rng.random(n), rng.random(n)
            attractor = phi * pbest[i] + (1 - phi) * g
            jump = beta * np.abs(mbest - x[i]) * np.log(1.0 / np.maximum(u, 1e-300))
            x[i] = np.clip(np.where(s < 0.5, attractor - jump, attractor + jump), lo, hi)
            f = obj(x[i])
            if f < pbest_f[i]:
                pbest[i], pbest_f[i] = x[i].copy(), f
        g = pbest[pbest_f.argmin()].copy()


def ref_ccd(obj, cfg, rng):
    """Geometric CCD, one joint at a time, frames from the numpy product of factors."""
    pre, mc, ms, m0 = obj.factors
    lo, hi, t = obj.lo, obj.hi, obj.target
    q = lo + rng.random(7) * (hi - lo)
    obj(q)
    for _ in range(cfg.max_iters):
        for i in range(6, -1, -1):
            c, s = np.cos(q), np.sin(q)
            frames, m = [], pre
            for j in range(7):
                frames.append(m)
                m = m @ (c[j] * mc[j] + s[j] * ms[j] + m0[j])
            e, z, p = m[:3, 3], frames[i][:3, 2], frames[i][:3, 3]
            u = (e - p) - z * (z @ (e - p))
            v = (t - p) - z * (z @ (t - p))
            want = q[i] + math.atan2(z @ np.cross(u, v), u @ v)
            twin = lo[i] + (want - lo[i]) % (2 * math.pi)
            cands = [twin if twin <= hi[i] else lo[i], lo[i], hi[i]]
            q[i] = max(cands, key=lambda a, w=want: math.cos(a - w))
            obj(q)


REFERENCES = {
    "de": ("scipy differential_evolution", ref_de, None),
    "pso": ("scikit-opt PSO", ref_pso, "sko"),
    "ga": ("scikit-opt GA (binary)", ref_ga, "sko"),
    "sa": ("scikit-opt SAFast", ref_sa, "sko"),
    "afsa": ("scikit-opt AFSA", ref_afsa, "sko"),
    "qpso": ("numpy loop (here)", ref_qpso, None),
    "ccd": ("numpy loop (here)", ref_ccd, None),
}


# ---------------------------------------------------------------------- runs
def run_method(name, robot, targets, n_latency, seed):
    solver = ikml.get_solver(name)
    problem = IKProblem(robot, targets)
    ikml.get_solver(name).solve(
        IKProblem(robot, targets[:2]),  # warm-up
        generator=torch.Generator().manual_seed(seed),
    )
    res = solver.solve(problem, generator=torch.Generator().manual_seed(seed))
    # one batched call: per-target time = the call's time / B (avg_time_s)
    row = table5_row(
        res.err_mm,
        res.success,
        res.iterations,
        torch.tensor([res.time_s], dtype=torch.float64),
        robot.within_limits(res.q),
    )
    lat = []
    for i in range(n_latency):
        t0 = time.perf_counter()
        solver.solve(
            IKProblem(robot, targets[i : i + 1]), generator=torch.Generator().manual_seed(seed + i)
        )
        lat.append(time.perf_counter() - t0)
    if lat:
        row.update(
            latency_best_s=min(lat), latency_worst_s=max(lat), latency_mean_s=float(np.mean(lat))
        )
    return row, res


def run_reference(name, cfg, robot, targets, seed):
    label, fn, needs = REFERENCES[name]
    if needs == "sko":
        try:
            import sko  # noqa: F401
        except ImportError:
            return {"reference": label, "skipped": "scikit-opt not installed"}
    chain = robot.kernel_chain(np.float64)[:2]
    factors = tuple(t.numpy() for t in robot.fk_factors())
    lim = robot.limits.numpy()
    errs, evals, times = [], [], []
    for i, target in enumerate(targets.numpy()):
        obj = Objective(chain, factors, target, lim[:, 0], lim[:, 1])
        rng = np.random.default_rng(seed + i)
        np.random.seed(seed + i)  # noqa: NPY002  (scikit-opt draws from the global RNG)
        t0 = time.perf_counter()
        try:
            fn(obj, cfg, rng)
        except _Solved:
            pass
        times.append(time.perf_counter() - t0)
        errs.append(obj.best_f)
        evals.append(obj.n_evals)
    errs = np.array(errs)
    return {
        "reference": label,
        "success_rate": float((errs < 1.0).mean()),
        "mean_err_mm": float(errs.mean()),
        "median_err_mm": float(np.median(errs)),
        "evals_mean": float(np.mean(evals)),
        "time_per_target_s": float(np.mean(times)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=100, help="targets")
    parser.add_argument("--n-ref", type=int, default=20, help="targets for the references")
    parser.add_argument("--n-latency", type=int, default=10, help="one-target calls per method")
    parser.add_argument("--targets", choices=["reachable", "sphere"], default="reachable")
    parser.add_argument("--methods", nargs="*", default=METHODS)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("outputs/benchmarks/bench_baselines.json"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    robot = ikml.load_robot("iiwa7")
    # the targets' stream must differ from the solvers' (seeded args.seed), or the initial
    # samples would be the very joint vectors that made the targets
    gen = torch.Generator().manual_seed(args.seed + 1_000_003)
    if args.targets == "reachable":
        targets = robot.fk(robot.sample_q(args.n, gen))
    else:
        from ikml.targets import sample_sphere

        targets = sample_sphere(robot, args.n, gen)

    rows, checks = {}, {}
    for name in args.methods:
        t0 = time.perf_counter()
        rows[name], res = run_method(name, robot, targets, args.n_latency, args.seed)
        print(f"{name:7s} done in {time.perf_counter() - t0:6.1f} s", flush=True)
        if name in REFERENCES and args.n_ref > 0:
            cfg = ikml.get_solver(name)
            ref = run_reference(name, cfg, robot, targets[: args.n_ref], args.seed)
            sub_err = res.err_mm[: args.n_ref].double()
            ours = ikml.get_solver(name).solve(
                IKProblem(robot, targets[: args.n_ref]),
                generator=torch.Generator().manual_seed(args.seed),
            )
            checks[name] = {
                **ref,
                "ours_success_rate": float(ours.success.double().mean()),
                "ours_mean_err_mm": float(ours.err_mm.double().mean()),
                "ours_time_per_target_s": rows[name]["avg_time_s"],
                "ours_time_per_target_s_on_subset": ours.time_s / args.n_ref,
                "subset_err_from_full_run_mm": float(sub_err.mean()),
            }
            if "time_per_target_s" in ref:
                checks[name]["speedup"] = ref["time_per_target_s"] / rows[name]["avg_time_s"]
            print(f"        reference {ref.get('reference')} done", flush=True)

    hdr = (
        f"{'method':7s} {'iters':>6s} {'best mm':>9s} {'worst mm':>9s} {'avg mm*':>9s} "
        f"{'SD mm':>8s} {'SR %':>5s} {'t/target ms':>11s} {'lat best':>8s} {'lat worst':>9s}"
        f" | paper: {'iters':>5s} {'avg mm':>8s} {'t s':>7s} {'SR':>4s}"
    )
    print(
        f"\nTable 5 on this machine ({args.n} {args.targets} targets, iiwa7, float64, "
        f"{args.threads} thread(s); latency = one-target call [ms]; *over the successful "
        "targets, as the paper)"
    )
    print(hdr)
    for name, r in rows.items():
        p = paper_table5_row(name)
        paper = (
            f"{p['iterations']:5d} {p['avg_fitness_mm']:8.3g} {p['avg_time_s']:7.3f} "
            f"{100 * p['success_rate']:4.0f}"
            if p
            else "    -        -       -    -"
        )
        print(
            f"{name:7s} {r['iterations']:6.1f} {r['best_fitness_mm']:9.2e} "
            f"{r['worst_fitness_mm']:9.3g} {r['avg_fitness_mm']:9.3g} {r['sd_mm']:8.3g} "
            f"{100 * r['success_rate']:5.0f} {1e3 * r['avg_time_s']:11.2f} "
            f"{1e3 * r.get('latency_best_s', math.nan):8.1f} "
            f"{1e3 * r.get('latency_worst_s', math.nan):9.1f} | paper: {paper}"
        )
    if checks:
        print(
            f"\nCross-check on the first {args.n_ref} targets, same population and budget, "
            "both stopping at 1 mm (mean error over all targets [mm]; time per target; ours = the "
            "batched run over all targets)"
        )
        print(
            f"{'method':7s} {'reference':30s} {'ref SR':>6s} {'ours SR':>7s} {'ref mean':>9s} "
            f"{'ours mean':>9s} {'ref evals':>9s} {'ref ms':>8s} {'ours ms':>8s} {'ratio':>7s}"
        )
        for name, c in checks.items():
            if "skipped" in c:
                print(f"{name:7s} {c['reference']:30s} skipped: {c['skipped']}")
                continue
            print(
                f"{name:7s} {c['reference']:30s} {100 * c['success_rate']:6.0f} "
                f"{100 * c['ours_success_rate']:7.0f} {c['mean_err_mm']:9.3g} "
                f"{c['ours_mean_err_mm']:9.3g} {c['evals_mean']:9.0f} "
                f"{1e3 * c['time_per_target_s']:8.2f} {1e3 * c['ours_time_per_target_s']:8.3f} "
                f"{c['speedup']:6.0f}x"
            )

    result = {
        "config": vars(args) | {"out": str(args.out)},
        "machine": platform.platform(),
        "cpu_count": os.cpu_count(),
        "torch": torch.__version__,
        "table5": rows,
        "paper_table5": {m: paper_table5_row(m) for m in rows if paper_table5_row(m)},
        "cross_check": checks,
    }
    write_result(args.out, result)
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
