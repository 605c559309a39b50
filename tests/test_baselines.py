"""Classical baselines (issue 6): NM, COBYLA, CCD, SA, GA, DE, PSO, QPSO, AFSA."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import ikml
from ikml.problem import IKProblem
from ikml.registry import conf_dir
from ikml.solvers import Pipeline, Solver
from ikml.solvers.ccd import CCD, ccd_joint_angle
from ikml.solvers.population import GA, PSO, SA, Bounds, reflect

pytestmark = pytest.mark.usefixtures("one_thread")


METHODS = ["nm", "cobyla", "ccd", "sa", "ga", "de", "pso", "qpso", "afsa"]

# small budgets: enough from seeds 0.05 rad away from a solution
SMALL = {
    "nm": {"max_iters": 400},
    "cobyla": {"max_iters": 400},
    "ccd": {"max_iters": 60},
    # a hot start wanders off the seed and the stay counter ends the run before it comes back
    "sa": {"max_iters": 60, "t_max": 0.01},
    "ga": {"max_iters": 60},
    "de": {"max_iters": 60},
    "pso": {"max_iters": 60},
    "qpso": {"max_iters": 80},
    # the visual range sets AFSA's search scale: match it to the seeds' spread
    "afsa": {"max_iters": 80, "pop_size": 10, "visual": 0.05},
}
TINY = {
    "nm": {"max_iters": 20},
    "cobyla": {"max_iters": 20},
    "ccd": {"max_iters": 2},
    "sa": {"max_iters": 2, "chain_length": 2},
    "ga": {"max_iters": 3},
    "de": {"max_iters": 3},
    "pso": {"max_iters": 3},
    "qpso": {"max_iters": 3},
    "afsa": {"max_iters": 3, "pop_size": 4},
}


def _easy_problem(robot, gen, b=8, s=30, noise_rad=0.05):
    """Targets FK(q_true) and s seeds (B, s, 7) within ±noise_rad of q_true (a whole initial
    population near the solution; one such seed alone is 10-20 mm off)."""
    q_true = robot.sample_q(b, gen)
    noise = noise_rad * (2 * torch.rand(b, s, 7, generator=gen, dtype=torch.float64) - 1)
    return IKProblem(robot, robot.fk(q_true), history=True), robot.clamp(q_true[:, None] + noise)


# ---------------------------------------------------------------------- configs and API
@pytest.mark.parametrize("method", METHODS)
def test_config_instantiates_a_solver(method):
    solver = ikml.get_solver(method)
    assert isinstance(solver, Solver)
    assert solver.name == method
    assert method in ikml.available_methods()


def test_solve_api_pso(iiwa7, gen):
    q = iiwa7.sample_q(5, gen)
    res = ikml.solve(iiwa7.fk(q), method="pso", seed=3)
    assert res.q.shape == (5, 7)
    assert res.success_rate >= 0.6
    assert bool(iiwa7.within_limits(res.q).all())


def test_unknown_option_is_refused():
    with pytest.raises(ValueError, match="pop_sizee"):
        ikml.get_solver("pso", pop_sizee=3)


@pytest.mark.parametrize("bad", [{"pop_size": 0}, {"max_iters": 0}, {"dtype": "float16"}])
def test_bad_hyperparameters_are_refused(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        PSO(**bad)


@pytest.mark.parametrize("method", ["ccd", "pso", "nm"])
def test_pose_targets_are_refused(iiwa7, gen, method):
    pose = iiwa7.fk_pose(iiwa7.sample_q(2, gen))
    with pytest.raises(ValueError, match="position targets"):
        ikml.get_solver(method).solve(IKProblem(iiwa7, pose))


# ---------------------------------------------------------------------- accuracy
@pytest.mark.parametrize("method", METHODS)
def test_solves_easy_targets_from_near_seeds(iiwa7, gen, method):
    problem, seeds = _easy_problem(iiwa7, gen)
    solver = ikml.get_solver(method, **SMALL[method])
    res = solver.solve(problem, seeds, generator=torch.Generator().manual_seed(0))
    assert res.success_rate >= 0.75, (method, res.err_mm)
    assert float(res.err_mm.median()) < 1.0
    assert res.history_mm is not None and res.history_mm.shape[1] == 8
    # best-so-far curves never go up (the paper's clipped curves)
    assert bool((res.history_mm.diff(dim=0) <= 1e-9).all())
    # the recorded final best is the returned candidate's error
    assert torch.allclose(res.history_mm[-1].double(), res.err_mm.double(), rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("method", ["pso", "de", "ccd"])
def test_solves_from_random_starts(iiwa7, gen, method):
    q = iiwa7.sample_q(10, gen)
    res = ikml.get_solver(method).solve(IKProblem(iiwa7, iiwa7.fk(q)), generator=gen)
    assert res.success_rate >= 0.7, res.err_mm


def test_early_stop_per_target(iiwa7, gen):
    """A target solved by its seed uses 0 iterations while the others keep going."""
    q = iiwa7.sample_q(3, gen)
    seeds = iiwa7.sample_q(3, gen)
    seeds[0] = q[0]
    res = PSO(max_iters=20).solve(IKProblem(iiwa7, iiwa7.fk(q)), seeds, generator=gen)
    assert int(res.iterations[0]) == 0
    assert int(res.iterations.max()) > 0
    assert float(res.err_mm[0]) < 1e-9


@pytest.mark.parametrize("method", ["ccd", "pso", "sa", "afsa"])
def test_compaction_keeps_the_bookkeeping(iiwa7, gen, method):
    """Half the targets solved by their seeds: compaction starts at iteration 0. Those targets
    keep their seeds' solution and 0 iterations; every reported error is that of its q."""
    q = iiwa7.sample_q(8, gen)
    seeds = iiwa7.sample_q(8, gen)
    seeds[::2] = q[::2]
    problem = IKProblem(iiwa7, iiwa7.fk(q), history=True)
    for compact in (True, False):
        solver = ikml.get_solver(method, compact=compact, **TINY[method])
        res = solver.solve(problem, seeds, generator=torch.Generator().manual_seed(3))
        assert res.iterations[::2].eq(0).all() and res.iterations[1::2].gt(0).all()
        assert torch.equal(res.q[::2], q[::2])
        assert torch.allclose(res.history_mm[-1].double(), res.err_mm.double(), atol=1e-9)
        assert res.history_mm.shape[0] == int(res.iterations.max()) + 1


# ---------------------------------------------------------------------- limits (hypothesis)
@settings(
    max_examples=4, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(seed=st.integers(0, 2**31 - 1), far=st.booleans())
@pytest.mark.parametrize("method", METHODS)
def test_results_respect_joint_limits(iiwa7, method, seed, far):
    g = torch.Generator().manual_seed(seed)
    q = iiwa7.sample_q(3, g)
    targets = iiwa7.fk(q)
    if far:  # unreachable targets push the search against the limits
        targets = targets * 3.0
    seeds = iiwa7.sample_q(3 * 2, g).reshape(3, 2, 7)
    seeds[:, 0] = iiwa7.limits[:, 1]  # a seed exactly on the upper limits
    res = ikml.get_solver(method, **TINY[method]).solve(
        IKProblem(iiwa7, targets), seeds, generator=g
    )
    assert bool(iiwa7.within_limits(res.q, tol_rad=0.0).all())
    assert bool(torch.isfinite(res.err_mm).all())


def test_reflect_stays_inside_and_fixes_inside_points(iiwa7, gen):
    lim = iiwa7.limits
    bounds = Bounds(lim[:, 0], lim[:, 1])
    x = 20 * torch.randn(500, 7, generator=gen, dtype=torch.float64)
    y = reflect(x, bounds)
    assert bool(iiwa7.within_limits(y, tol_rad=0.0).all())
    inside = iiwa7.sample_q(50, gen)
    assert torch.allclose(reflect(inside, bounds), inside, atol=1e-12)


# ---------------------------------------------------------------------- determinism
@pytest.mark.parametrize("method", METHODS)
def test_deterministic_under_a_seed(iiwa7, method):
    q = iiwa7.sample_q(3, torch.Generator().manual_seed(5))
    problem = IKProblem(iiwa7, iiwa7.fk(q))
    solver = ikml.get_solver(method, **TINY[method])
    a = solver.solve(problem, generator=torch.Generator().manual_seed(11))
    b = solver.solve(problem, generator=torch.Generator().manual_seed(11))
    c = solver.solve(problem, generator=torch.Generator().manual_seed(12))
    assert torch.equal(a.q, b.q) and torch.equal(a.iterations, b.iterations)
    assert not torch.equal(a.q, c.q)


def test_float32_runs_and_reports_float64_error(iiwa7, gen):
    problem, seeds = _easy_problem(iiwa7, gen, b=4)
    res = SA(dtype="float32", max_iters=30).solve(problem, seeds, generator=gen)
    assert res.q.dtype == torch.float32
    assert bool(torch.isfinite(res.err_mm).all())


def test_device_follows_targets(iiwa7, device):
    g = torch.Generator(device=device).manual_seed(0)
    q = iiwa7.sample_q(4, g, device=device)
    problem = IKProblem(iiwa7, iiwa7.fk(q))
    for solver in (PSO(max_iters=5), GA(max_iters=5), CCD(max_iters=2)):
        res = solver.solve(problem, generator=g)
        assert res.q.device == q.device


# ---------------------------------------------------------------------- CCD kernel
def test_ccd_joint_angle_is_the_best_single_joint_move(iiwa7, gen):
    """Against a dense scan of the joint's range: the closed form is at least as good."""
    q = iiwa7.sample_q(6, gen)
    targets = iiwa7.fk(iiwa7.sample_q(6, gen))
    pose, jac = iiwa7.fk_jacobian_unchecked(q)
    for i in (0, 3, 6):
        lo, hi = iiwa7.limits[i].tolist()
        new = ccd_joint_angle(jac[:, :, i], pose[:, :3, 3], targets, q[:, i], lo, hi)
        assert bool(((new >= lo) & (new <= hi)).all())
        q_new = q.clone()
        q_new[:, i] = new
        err_new = torch.linalg.norm(iiwa7.fk(q_new) - targets, dim=-1)
        scan = torch.linspace(lo, hi, 2001, dtype=torch.float64)
        q_scan = q[:, None].repeat(1, scan.numel(), 1)
        q_scan[:, :, i] = scan
        err_scan = torch.linalg.norm(iiwa7.fk(q_scan) - targets[:, None], dim=-1).min(dim=1)
        assert bool((err_new <= err_scan.values + 1e-9).all())


# ---------------------------------------------------------------------- scipy methods
def _fk_factors(robot):
    return tuple(t.numpy() for t in robot.fk_factors())


def numpy_fk(factors, q: np.ndarray) -> np.ndarray:
    """The references' own FK: P_0 Π (cos q_i Mc_i + sin q_i Ms_i + M0_i), one row, numpy."""
    pre, mc, ms, m0 = factors
    t = pre
    for i in range(q.shape[0]):
        t = t @ (np.cos(q[i]) * mc[i] + np.sin(q[i]) * ms[i] + m0[i])
    return t[:3, 3]


def test_reference_fk_and_the_compiled_objective_match_robot(robot, gen):
    from ikml.kernels.chain import position_error_m

    q = robot.sample_q(5, gen)
    factors = _fk_factors(robot)
    pos = np.stack([numpy_fk(factors, row.numpy()) for row in q])
    np.testing.assert_allclose(pos, robot.fk(q).numpy(), atol=1e-12)
    pre, post, _ = robot.kernel_chain()
    target = np.array([0.3, -0.2, 0.5])
    for row, p in zip(q.numpy(), pos):
        assert abs(position_error_m(row, target, pre, post) - np.linalg.norm(p - target)) < 1e-12


def test_process_pool_matches_serial(iiwa7, gen):
    problem, seeds = _easy_problem(iiwa7, gen, b=4)
    serial = ikml.get_solver("nm", max_iters=300).solve(problem, seeds)
    pooled = ikml.get_solver("nm", max_iters=300, n_workers=2).solve(problem, seeds)
    assert torch.equal(serial.q, pooled.q)


# ---------------------------------------------------------------------- composition
def test_pso_seeds_a_newton_stage(iiwa7, gen):
    """Any baseline is a Solver, so a Pipeline composes it with another stage."""
    q = iiwa7.sample_q(6, gen)
    problem = IKProblem(iiwa7, iiwa7.fk(q))
    pipe = Pipeline([PSO(max_iters=10), CCD(max_iters=100)], name="pso+ccd")
    res = pipe.solve(problem, generator=gen)
    alone = PSO(max_iters=10).solve(problem, generator=torch.Generator().manual_seed(1234))
    assert res.success_rate >= alone.success_rate
    assert "0:pso" in res.stage_times_s and "1:ccd" in res.stage_times_s


# ---------------------------------------------------------------------- batched == per target
# The references below are plain per-target loops over individuals in numpy, written from the
# papers' pseudocode. They consume the *same* random tensors as the batched solver (drawn for the
# whole batch from an identically seeded generator, in the documented order) and read their own
# target's slice, so a batched run must reproduce each target's reference run exactly.
def _np_fit(factors, target, x):
    return 1000.0 * float(np.linalg.norm(numpy_fk(factors, x) - target))


def _ref_pso(robot, targets, seed, pop, iters, w, c1, c2, tol_mm):
    g = torch.Generator().manual_seed(seed)
    b, n = targets.shape[0], robot.dof
    lo, hi = robot.limits[:, 0].numpy(), robot.limits[:, 1].numpy()
    x_all = (
        robot.limits[:, 0]
        + torch.rand(b, pop, n, generator=g, dtype=torch.float64)
        * (robot.limits[:, 1] - robot.limits[:, 0])
    ).numpy()
    v_all = (
        (2 * torch.rand(b, pop, n, generator=g, dtype=torch.float64) - 1)
        * (robot.limits[:, 1] - robot.limits[:, 0])
    ).numpy()
    draws = [
        (
            torch.rand(b, pop, n, generator=g, dtype=torch.float64).numpy(),
            torch.rand(b, pop, n, generator=g, dtype=torch.float64).numpy(),
        )
        for _ in range(iters)
    ]
    factors, out = _fk_factors(robot), []
    for t in range(b):
        target = targets[t].numpy()
        x, v = x_all[t].copy(), v_all[t].copy()
        pbest, pbest_f = x.copy(), np.array([_np_fit(factors, target, xi) for xi in x])
        gbest, gbest_f = pbest[pbest_f.argmin()].copy(), pbest_f.min()
        used = 0
        for it in range(iters):
            if gbest_f < tol_mm:
                break
            r1, r2 = draws[it][0][t], draws[it][1][t]
            for i in range(pop):
                v[i] = w * v[i] + c1 * r1[i] * (pbest[i] - x[i]) + c2 * r2[i] * (gbest - x[i])
                x[i] = np.clip(x[i] + v[i], lo, hi)
                f = _np_fit(factors, target, x[i])
                if f < pbest_f[i]:
                    pbest[i], pbest_f[i] = x[i].copy(), f
            i_best = pbest_f.argmin()
            if pbest_f[i_best] < gbest_f:
                gbest, gbest_f = pbest[i_best].copy(), pbest_f[i_best]
            used += 1
        out.append((gbest, gbest_f, used))
    return out


def _ref_ga(robot, targets, seed, pop, iters, mut, cross_p, k, alpha, bits, tol_mm):
    g = torch.Generator().manual_seed(seed)
    b, n = targets.shape[0], robot.dof
    lo_t, hi_t = robot.limits[:, 0], robot.limits[:, 1]
    lo, hi, span = lo_t.numpy(), hi_t.numpy(), (hi_t - lo_t).numpy()
    f64 = torch.float64
    x_all = (lo_t + torch.rand(b, pop, n, generator=g, dtype=f64) * (hi_t - lo_t)).numpy()
    draws = []
    for _ in range(iters):
        draws.append(
            [
                torch.randint(0, pop, (b, pop, 2, k), generator=g).numpy(),
                torch.rand(b, pop, n, generator=g, dtype=f64).numpy(),
                torch.rand(b, pop, 1, generator=g, dtype=f64).numpy(),
                torch.rand(b, pop, n, generator=g, dtype=f64).numpy(),
                torch.randint(1, bits + 1, (b, pop, n), generator=g).numpy(),
                torch.rand(b, pop, n, generator=g, dtype=f64).numpy(),
            ]
        )
    p_gene = 1.0 - (1.0 - mut) ** bits
    factors, out = _fk_factors(robot), []
    for t in range(b):
        target = targets[t].numpy()
        x = x_all[t].copy()
        f = np.array([_np_fit(factors, target, xi) for xi in x])
        best_x, best_f, used = x[f.argmin()].copy(), f.min(), 0
        for it in range(iters):
            if best_f < tol_mm:
                break
            ent, u, cross, flip, bit, down = (d[t] for d in draws[it])
            children = np.empty_like(x)
            for i in range(pop):
                p1 = x[ent[i, 0][np.argmin(f[ent[i, 0]])]]
                p2 = x[ent[i, 1][np.argmin(f[ent[i, 1]])]]
                child = (
                    p1 + (u[i] * (1 + 2 * alpha) - alpha) * (p2 - p1)
                    if cross[i, 0] < cross_p
                    else p1.copy()
                )
                for j in range(n):
                    if flip[i, j] < p_gene:
                        child[j] += (
                            (-1.0 if down[i, j] < 0.5 else 1.0) * 2.0 ** -bit[i, j] * span[j]
                        )
                    y = np.remainder(child[j] - lo[j], 2 * span[j])
                    y = 2 * span[j] - y if y > span[j] else y
                    child[j] = min(max(lo[j] + y, lo[j]), hi[j])
                children[i] = child
            fc = np.array([_np_fit(factors, target, c) for c in children])
            if fc.min() < best_f:
                best_x, best_f = children[fc.argmin()].copy(), fc.min()
            merged_x, merged_f = np.concatenate([x, children]), np.concatenate([f, fc])
            keep = np.argsort(merged_f, kind="stable")[:pop]
            x, f = merged_x[keep], merged_f[keep]
            used += 1
        out.append((best_x, best_f, used))
    return out


def test_batched_pso_equals_per_target_reference(iiwa7):
    q = iiwa7.sample_q(3, torch.Generator().manual_seed(21))
    targets = iiwa7.fk(q)
    solver = PSO(pop_size=8, max_iters=25, compact=False)
    res = solver.solve(IKProblem(iiwa7, targets), generator=torch.Generator().manual_seed(7))
    ref = _ref_pso(iiwa7, targets, 7, 8, 25, solver.w, solver.c1, solver.c2, 1.0)
    for t, (x, f, used) in enumerate(ref):
        np.testing.assert_allclose(res.q[t].numpy(), x, atol=1e-9)
        assert math.isclose(float(res.err_mm[t]), f, rel_tol=1e-6, abs_tol=1e-9)
        assert int(res.iterations[t]) == used


def test_batched_ga_equals_per_target_reference(iiwa7):
    q = iiwa7.sample_q(3, torch.Generator().manual_seed(22))
    targets = iiwa7.fk(q)
    solver = GA(pop_size=10, max_iters=15, mutation_rate=0.02, compact=False)
    res = solver.solve(IKProblem(iiwa7, targets), generator=torch.Generator().manual_seed(8))
    ref = _ref_ga(
        iiwa7,
        targets,
        8,
        10,
        15,
        0.02,
        solver.crossover_rate,
        solver.tournament_size,
        solver.blend_alpha,
        solver.bits,
        1.0,
    )
    for t, (x, f, used) in enumerate(ref):
        np.testing.assert_allclose(res.q[t].numpy(), x, atol=1e-9)
        assert math.isclose(float(res.err_mm[t]), f, rel_tol=1e-6, abs_tol=1e-9)
        assert int(res.iterations[t]) == used


# ---------------------------------------------------------------------- sweep configs
SWEEPS = sorted(
    p.stem for p in (conf_dir() / "sweep").glob("*.yaml") if not p.stem.endswith("_optuna")
)
OPTUNA_SWEEPS = sorted(p.stem for p in (conf_dir() / "sweep").glob("*_optuna.yaml"))


def test_there_are_sweeps_for_every_tuned_method():
    tuned = {s.split("_")[0] for s in SWEEPS}
    assert tuned == {"ga", "de", "sa", "pso", "afsa"}


@pytest.mark.parametrize("sweep", SWEEPS)
def test_sweep_config_composes_and_every_node_instantiates(sweep, tmp_path):
    from hydra import compose, initialize_config_dir
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.types import RunMode

    method = sweep.split("_")[0]
    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        cfg = compose(
            "eval",
            overrides=[f"solver={method}", f"+sweep={sweep}", f"paths.output_dir={tmp_path}"],
            return_hydra_config=True,
        )
        assert cfg.hydra.mode == RunMode.MULTIRUN
        assert cfg.tuning.solver == cfg.solver.name == method
        assert cfg.eval.batch is True
        parser = OverridesParser.create()
        params = dict(cfg.hydra.sweeper.params)
        assert list(
            parser.parse_overrides([f"eval.solve_seed={params.pop('eval.solve_seed')}"])[
                0
            ].sweep_iterator()
        ) == [1, 2, 3, 4, 5]
        assert params
        for key, spec in params.items():
            assert key.startswith("solver.") and key.split(".", 1)[1] in cfg.solver, key
            values = list(parser.parse_overrides([f"{key}={spec}"])[0].sweep_iterator())
            assert len(values) >= 5
            for value in (values[0], values[-1]):
                solver = ikml.get_solver(method, **{key.split(".", 1)[1]: value})
                assert isinstance(solver, Solver)


@pytest.mark.parametrize("sweep", OPTUNA_SWEEPS)
def test_optuna_sweep_composes_with_its_solver(sweep, tmp_path):
    """The Optuna sweeper and joblib launcher plugins resolve, and every searched key is a key of
    the solver that instantiates at both ends of its interval."""
    import re

    from hydra import compose, initialize_config_dir

    method = sweep.split("_")[0]
    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        cfg = compose(
            "eval",
            overrides=[f"solver={method}", f"+sweep={sweep}", f"paths.output_dir={tmp_path}"],
            return_hydra_config=True,
        )
    assert "optuna" in cfg.hydra.sweeper._target_.lower()
    assert "joblib" in cfg.hydra.launcher._target_.lower()
    assert cfg.tuning.solver == cfg.solver.name == method
    for key, spec in cfg.hydra.sweeper.params.items():
        name = key.split(".", 1)[1]
        assert key.startswith("solver.") and name in cfg.solver, key
        lo, hi = (float(v) for v in re.findall(r"interval\(([^,]+),([^)]+)\)", spec)[0])
        cast = int if spec.startswith("int(") else float
        for value in (cast(lo), cast(hi)):
            assert isinstance(ikml.get_solver(method, **{name: value}), Solver)
