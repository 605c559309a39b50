"""The refinement engine: NR / LM over position and pose targets, restarts, limits, gradients."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import ikml
from ikml.lsq import damped_step, spd_solve
from ikml.problem import IKProblem
from ikml.solvers import LevenbergMarquardt, NewtonRaphson, Pipeline, Solver

SOLVERS = {
    "nr": lambda **kw: NewtonRaphson(**{"max_iters": 30, "retries": [4, 16], **kw}),
    "lm": lambda **kw: LevenbergMarquardt(**{"max_iters": 20, "retries": [4, 16], **kw}),
}


def _reachable(robot, n, seed, pose=False, dtype=torch.float64):
    q_true = robot.sample_q(n, torch.Generator().manual_seed(seed))
    targets = robot.fk_pose(q_true) if pose else robot.fk(q_true)
    return q_true, targets.to(dtype)


@pytest.mark.parametrize("method", sorted(SOLVERS))
@pytest.mark.parametrize("pose", [False, True], ids=["position", "pose"])
@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_solves_reachable_targets(iiwa7, method, pose, dtype):
    _, targets = _reachable(iiwa7, 200, seed=11, pose=pose)
    solver = SOLVERS[method](dtype=dtype)
    res = solver.solve(IKProblem(iiwa7, targets), generator=torch.Generator().manual_seed(5))
    assert res.q.shape == (200, 7)
    assert res.q.dtype == getattr(torch, dtype)
    assert res.success_rate >= 0.97
    assert bool(iiwa7.within_limits(res.q).all())
    # the reported error is the true FK error of the returned q
    err_mm = (
        iiwa7.fk(res.q.double()) - targets[:, :3, 3] if pose else iiwa7.fk(res.q.double()) - targets
    ).norm(dim=-1) * 1000
    torch.testing.assert_close(res.err_mm.double(), err_mm, atol=1e-6, rtol=0)
    assert bool((res.err_mm[res.success] < 1.0).all())
    if pose:
        assert bool((res.rot_err_deg[res.success] < 1.0).all())


def test_restarts_raise_success(iiwa7):
    _, targets = _reachable(iiwa7, 400, seed=3)
    problem = IKProblem(iiwa7, targets)
    single = LevenbergMarquardt(max_iters=15, retries=[]).solve(
        problem, generator=torch.Generator().manual_seed(0)
    )
    multi = LevenbergMarquardt(max_iters=15, retries=[4, 16]).solve(
        problem, generator=torch.Generator().manual_seed(0)
    )
    assert single.success_rate < 0.99 <= multi.success_rate
    # restarts only add iterations to the targets that needed them
    assert bool((multi.iterations[single.success] == single.iterations[single.success]).all())
    assert bool((multi.iterations[~single.success] > single.iterations[~single.success]).all())


def test_history_is_monotone_and_sticky(iiwa7):
    q_true, targets = _reachable(iiwa7, 64, seed=4)
    seeds = q_true.clone()
    seeds[32:] = iiwa7.sample_q(32, torch.Generator().manual_seed(9))  # half start solved
    res = LevenbergMarquardt(max_iters=20, retries=[]).solve(
        IKProblem(iiwa7, targets, history=True), seeds
    )
    hist = res.history_mm
    assert hist.shape[1] == 64 and hist.shape[0] >= 2
    assert bool((hist[1:] <= hist[:-1] + 1e-12).all())
    torch.testing.assert_close(hist[-1], res.err_mm)
    # a target whose seed already solves it is returned as is, with no iteration
    torch.testing.assert_close(res.q[:32], q_true[:32])
    assert bool((res.iterations[:32] == 0).all())


def test_converged_target_is_never_made_worse(iiwa7):
    """A seed inside tolerance is frozen even when a Newton step from it would move it."""
    q_true, targets = _reachable(iiwa7, 16, seed=21)
    near = iiwa7.clamp(q_true + 2e-4)  # within 1 mm, not exact
    problem = IKProblem(iiwa7, targets)
    before = problem.result(near).err_mm
    assert bool((before < 1.0).all())
    res = NewtonRaphson(max_iters=5).solve(problem, near)
    assert bool((res.err_mm <= before).all())
    torch.testing.assert_close(res.q, near)


@settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    target=st.tuples(*[st.floats(-1.5, 1.5) for _ in range(3)]),
    seed=st.integers(0, 2**31 - 1),
    method=st.sampled_from(sorted(SOLVERS)),
)
def test_limits_never_violated(iiwa7, target, seed, method):
    targets = torch.tensor([target], dtype=torch.float64)
    seeds = iiwa7.sample_q(1, torch.Generator().manual_seed(seed))
    res = SOLVERS[method](max_iters=10, retries=[2]).solve(
        IKProblem(iiwa7, targets), seeds, generator=torch.Generator().manual_seed(seed)
    )
    assert bool(iiwa7.within_limits(res.q, tol_rad=0.0).all())
    assert bool(torch.isfinite(res.q).all()) and bool(torch.isfinite(res.err_mm).all())


def test_unreachable_targets_are_flagged(iiwa7):
    centre = iiwa7.shoulder_m
    far = centre + torch.tensor([[2.0, 0.0, 0.0], [0.0, -1.5, 0.5]], dtype=torch.float64)
    _q_true, near = _reachable(iiwa7, 2, seed=8)
    targets = torch.cat([far, near])
    res = LevenbergMarquardt(max_iters=20, n_seeds=64, retries=[4]).solve(
        IKProblem(iiwa7, targets), generator=torch.Generator().manual_seed(0)
    )
    assert res.success.tolist() == [False, False, True, True]
    assert bool(torch.isfinite(res.err_mm).all())
    # the closest configuration found is about as far as the arm's reach allows
    gap_mm = ((far - centre).norm(dim=-1) - iiwa7.reach_m) * 1000
    assert bool((res.err_mm[:2] >= gap_mm - 1e-6).all())
    assert bool((res.err_mm[:2] <= gap_mm + 50).all())


def test_singular_configurations_do_not_blow_up(iiwa7):
    # q = 0 is the stretched arm with the wrist on the base axis: J loses rank
    q_sing = torch.zeros(3, 7, dtype=torch.float64)
    targets = iiwa7.fk(q_sing) + torch.tensor(
        [[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, 0.0, 0.05]], dtype=torch.float64
    )
    for solver in (NewtonRaphson(max_iters=20), LevenbergMarquardt(max_iters=20)):
        res = solver.solve(IKProblem(iiwa7, targets, history=True), q_sing)
        assert bool(torch.isfinite(res.q).all())
        assert bool(torch.isfinite(res.history_mm).all())
        assert bool(iiwa7.within_limits(res.q).all())


def test_refine_joints_leaves_other_joints_untouched(iiwa7):
    q_true, targets = _reachable(iiwa7, 32, seed=2)
    seeds = q_true.clone()
    seeds[:, :3] = iiwa7.sample_q(32, torch.Generator().manual_seed(3))[:, :3]
    solver = NewtonRaphson(max_iters=30, refine_joints=[0, 1, 2], retries=[4])
    res = solver.solve(IKProblem(iiwa7, targets), seeds, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(res.q[:, 3:], seeds[:, 3:], rtol=0, atol=0)
    assert bool((res.q[:, :3] != seeds[:, :3]).any())
    assert res.success_rate > 0.5  # the wrist already sits where q_true put it


def test_refine_joints_rejects_bad_indices(iiwa7):
    _, targets = _reachable(iiwa7, 2, seed=1)
    with pytest.raises(ValueError, match="refine_joints"):
        NewtonRaphson(refine_joints=[0, 7]).solve(IKProblem(iiwa7, targets))


def test_deterministic_under_a_seed(iiwa7):
    _, targets = _reachable(iiwa7, 50, seed=6)
    problem = IKProblem(iiwa7, targets)
    a = LevenbergMarquardt().solve(problem, generator=torch.Generator().manual_seed(42))
    b = LevenbergMarquardt().solve(problem, generator=torch.Generator().manual_seed(42))
    c = LevenbergMarquardt().solve(problem, generator=torch.Generator().manual_seed(43))
    torch.testing.assert_close(a.q, b.q, rtol=0, atol=0)
    assert not torch.equal(a.q, c.q)


def test_batched_equals_per_target(iiwa7):
    _q_true, targets = _reachable(iiwa7, 6, seed=12)
    seeds = iiwa7.sample_q(6, torch.Generator().manual_seed(13))
    solver = LevenbergMarquardt(max_iters=20, retries=[])
    batched = solver.solve(IKProblem(iiwa7, targets), seeds)
    for i in range(6):
        one = solver.solve(IKProblem(iiwa7, targets[i : i + 1]), seeds[i : i + 1])
        torch.testing.assert_close(one.q[0], batched.q[i], atol=1e-12, rtol=0)
        assert int(one.iterations[0]) == int(batched.iterations[i])


def test_differentiable_mode_gradcheck(iiwa7):
    q_true, targets = _reachable(iiwa7, 2, seed=14)
    seeds0 = iiwa7.clamp(q_true + 0.1)
    # an unattainable tolerance keeps every row iterating, so the map seeds -> q is smooth
    problem = IKProblem(iiwa7, targets, tol_mm=1e-12)
    solver = LevenbergMarquardt(max_iters=3, retries=[], differentiable=True)

    def refine(seeds):
        return solver.solve(problem, seeds).q

    assert torch.autograd.gradcheck(refine, (seeds0.clone().requires_grad_(),), eps=1e-6, atol=1e-5)


def test_gradient_reaches_the_seeds_only_in_differentiable_mode(iiwa7):
    q_true, targets = _reachable(iiwa7, 4, seed=15)
    seeds = (q_true + 0.2).clamp(-1.0, 1.0).requires_grad_()
    problem = IKProblem(iiwa7, targets)
    res = LevenbergMarquardt(max_iters=5, differentiable=True).solve(problem, seeds)
    res.q.square().sum().backward()
    assert seeds.grad is not None and bool(torch.isfinite(seeds.grad).all())
    assert float(seeds.grad.abs().sum()) > 0
    off = LevenbergMarquardt(max_iters=5).solve(problem, seeds)
    assert not off.q.requires_grad


def test_callback_sees_every_iteration(iiwa7):
    _, targets = _reachable(iiwa7, 8, seed=16)
    seen = []
    solver = LevenbergMarquardt(
        max_iters=10, retries=[], callback=lambda it, err_mm: seen.append((it, err_mm.shape))
    )
    res = solver.solve(IKProblem(iiwa7, targets), generator=torch.Generator().manual_seed(1))
    assert [it for it, _ in seen] == list(range(len(seen)))
    assert len(seen) == res.history_mm.shape[0]


@pytest.mark.parametrize("m", [3, 6])
def test_spd_solve_matches_linalg(m):
    g = torch.Generator().manual_seed(0)
    jac = torch.randn(m, 7, 50, generator=g, dtype=torch.float64)
    a = (jac[:, None] * jac[None]).sum(2) + 1e-3 * torch.eye(m, dtype=torch.float64)[..., None]
    b = torch.randn(m, 50, generator=g, dtype=torch.float64)
    expected = torch.linalg.solve(a.permute(2, 0, 1), b.T).T
    torch.testing.assert_close(spd_solve(a, b), expected)
    # the damped step equals the 7x7 normal equations (push-through identity)
    lam = torch.rand(50, generator=g, dtype=torch.float64)
    dq = damped_step(jac, b, lam)
    jb = jac.permute(2, 0, 1)  # (N, m, 7)
    normal = jb.transpose(1, 2) @ jb + lam[:, None, None] * torch.eye(7, dtype=torch.float64)
    ref = torch.linalg.solve(normal, (jb.transpose(1, 2) @ b.T[..., None])[..., 0]).T
    torch.testing.assert_close(dq, ref)


def test_bad_inputs_raise_clear_errors(iiwa7):
    _, targets = _reachable(iiwa7, 3, seed=17)
    solver = LevenbergMarquardt()
    with pytest.raises(ValueError, match="non-finite"):
        IKProblem(iiwa7, torch.tensor([[0.1, math.nan, 0.3]], dtype=torch.float64))
    with pytest.raises(ValueError, match=r"\(B, 3\)"):
        IKProblem(iiwa7, torch.zeros(3, 2, dtype=torch.float64))
    outside = torch.zeros(3, 7, dtype=torch.float64)
    outside[1, 3] = 3.0
    with pytest.raises(ValueError, match=r"seeds\[1, 0\].*outside the joint limits"):
        solver.solve(IKProblem(iiwa7, targets), outside)
    with pytest.raises(ValueError, match="seeds must be"):
        solver.solve(IKProblem(iiwa7, targets), torch.zeros(2, 7, dtype=torch.float64))
    with pytest.raises(ValueError, match="max_iters"):
        LevenbergMarquardt(max_iters=0)
    with pytest.raises(ValueError, match="dtype"):
        LevenbergMarquardt(dtype="float16")
    with pytest.raises(ValueError, match="unknown method 'nope'"):
        ikml.solve(targets, method="nope")
    with pytest.raises(ValueError, match="no option 'max_iter'"):
        ikml.solve(targets, method="lm", max_iter=3)
    with pytest.raises(ValueError, match="non-finite"):
        ikml.solve(np.array([[np.inf, 0.0, 0.5]]), method="lm")


def test_solve_api_numpy_and_overrides(iiwa7):
    q_true, targets = _reachable(iiwa7, 20, seed=18)
    res = ikml.solve(targets.numpy(), method="lm", seed=3, max_iters=25)
    assert isinstance(res.q, torch.Tensor) and res.q.shape == (20, 7)
    assert res.success_rate == 1.0
    again = ikml.solve(targets.numpy(), method="lm", seed=3, max_iters=25)
    torch.testing.assert_close(res.q, again.q, rtol=0, atol=0)
    pose = ikml.solve(iiwa7.fk_pose(q_true), method="nr", seed=3)
    assert pose.rot_err_deg is not None and pose.success_rate >= 0.95
    solver = ikml.get_solver("nr", max_iters=7, retries=[])
    assert isinstance(solver, Solver) and solver.max_iters == 7 and solver.retries == []
    # a hybrid's nested option whose default is null is an option all the same
    hybrid = ikml.get_solver("dtlm", **{"stages.1.threads": 1, "stages.1.n_seeds": 2})
    assert hybrid.stages[1].threads == 1 and hybrid.stages[1].n_seeds == 2
    with pytest.raises(ValueError, match=r"no option 'stages\.1\.thread'"):
        ikml.get_solver("dtlm", **{"stages.1.thread": 1})


def test_pipeline_never_makes_a_target_worse(iiwa7):
    q_true, targets = _reachable(iiwa7, 40, seed=19)
    problem = IKProblem(iiwa7, targets)
    exact = _FixedSolver(q_true)  # a perfect "predictor"
    # a refiner that cannot help: one iteration of a tiny step from a bad seed
    bad = LevenbergMarquardt(name="weak", max_iters=1, k=1e6)
    res = Pipeline([exact, bad], name="exact+weak").solve(problem)
    torch.testing.assert_close(res.q, q_true)
    assert set(res.stage_times_s) == {"0:fixed", "1:weak"}
    hybrid = Pipeline([_FixedSolver(iiwa7.clamp(q_true + 0.3)), LevenbergMarquardt()])
    out = hybrid.solve(problem, generator=torch.Generator().manual_seed(0))
    assert out.success_rate == 1.0 and isinstance(hybrid, Solver)


class _FixedSolver:
    name = "fixed"

    def __init__(self, q):
        self.q = q

    def solve(self, problem, seeds=None, *, generator=None):
        return problem.result(self.q)


def test_runs_on_the_targets_device(iiwa7, device):
    _, targets = _reachable(iiwa7, 64, seed=20)
    res = LevenbergMarquardt().solve(
        IKProblem(iiwa7, targets.to(device)), generator=torch.Generator(device).manual_seed(0)
    )
    assert res.q.device.type == device.type and res.err_mm.device.type == device.type
    assert res.success_rate >= 0.98


@pytest.mark.parametrize("backend", ["torch", "kernel"])
def test_auto_seed_count_fits_the_backend(iiwa7, backend):
    """torch: 8 seeds for one target (seeds are nearly free there), 1 from 64 targets on; the
    compiled kernel pays for every seed and always takes 1."""
    _, targets = _reachable(iiwa7, 1, seed=23)
    problem = IKProblem(iiwa7, targets)

    def run(n_seeds, p=problem):
        return LevenbergMarquardt(n_seeds=n_seeds, retries=[], backend=backend).solve(
            p, generator=torch.Generator().manual_seed(4)
        )

    auto, eight, one = run(None), run(8), run(1)
    tiny = eight if backend == "torch" else one
    torch.testing.assert_close(auto.q, tiny.q, rtol=0, atol=0)
    assert not torch.equal(eight.q, one.q)
    # from 64 targets on, one seed each
    _, many = _reachable(iiwa7, 64, seed=24)
    big = IKProblem(iiwa7, many)
    torch.testing.assert_close(run(None, big).q, run(1, big).q, rtol=0, atol=0)
