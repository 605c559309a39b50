"""IK the way robots use it: objectives over several solutions (closest, posture,
manipulability), every distinct solution, and paths warm-started waypoint to waypoint."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import ikml
from ikml.objectives import manipulability, objective_values
from ikml.problem import IKProblem
from ikml.solvers import LevenbergMarquardt
from ikml.solvers.ranked import ObjectiveSolver


def _poses(robot, n: int, seed: int):
    q = robot.sample_q(n, torch.Generator().manual_seed(seed))
    return q, robot.fk_pose(q)


def test_closest_is_never_farther_than_the_first_solution_and_stays_solved(iiwa7):
    q, poses = _poses(iiwa7, 200, 1)
    near = iiwa7.clamp(q + 0.3 * torch.randn(q.shape, generator=torch.Generator().manual_seed(2)))
    first = ikml.solve(poses, method="lm")
    closest = ikml.solve(poses, method="lm", objective="closest", q_current=near)
    assert closest.success_rate == 1.0
    d_first = ((first.q - near) ** 2).sum(1)
    d_closest = ((closest.q - near) ** 2).sum(1)
    # the warm start is one of the hypotheses, so the ranking can only get closer or stay
    assert (d_closest <= d_first + 1e-12).float().mean() >= 0.95
    assert d_closest.mean() < 0.5 * d_first.mean()
    assert bool(iiwa7.within_limits(closest.q, tol_rad=0.0).all())


def test_closest_needs_q_current_and_checks_it(iiwa7):
    _, poses = _poses(iiwa7, 3, 3)
    with pytest.raises(ValueError, match="needs q_current"):
        ikml.solve(poses, method="lm", objective="closest")
    with pytest.raises(ValueError, match=r"q_current\[0, 0\].*outside the joint limits"):
        ikml.solve(poses, method="lm", objective="closest", q_current=torch.full((3, 7), 9.0))
    with pytest.raises(ValueError, match="q_current must be"):
        ikml.solve(poses, method="lm", objective="closest", q_current=torch.zeros(3, 7, 1))
    with pytest.raises(ValueError, match="objective must be one of"):
        ikml.solve(poses, method="lm", objective="fastest")
    with pytest.raises(ValueError, match="posture' needs q_ref"):
        ikml.solve(poses, method="lm", objective="posture")
    with pytest.raises(ValueError, match="apply to an objective or n_solutions"):
        ikml.solve(poses, method="lm", n_hypotheses=4)


def test_posture_and_weights_pull_toward_the_reference(iiwa7):
    _, poses = _poses(iiwa7, 100, 4)
    ref = torch.zeros(7, dtype=torch.float64)
    free = ikml.solve(poses, method="lm")
    posed = ikml.solve(poses, method="lm", objective="posture", q_ref=ref, n_hypotheses=16)
    assert posed.success_rate == 1.0
    assert (posed.q**2).sum(1).mean() < (free.q**2).sum(1).mean()
    # a heavy weight on joint 4 (the elbow) keeps it nearer the reference than without
    weights = [0.01, 0.01, 0.01, 100.0, 0.01, 0.01, 0.01]
    elbow = ikml.solve(poses, method="lm", objective="posture", q_ref=ref, n_hypotheses=16,
                       joint_weights=weights)  # fmt: skip
    assert elbow.q[:, 3].abs().mean() <= posed.q[:, 3].abs().mean() + 1e-9


def test_manipulability_ranks_by_yoshikawas_measure(iiwa7):
    q, poses = _poses(iiwa7, 100, 5)
    first = ikml.solve(poses, method="lm")
    best = ikml.solve(poses, method="lm", objective="manipulability", n_hypotheses=16)
    assert best.success_rate == 1.0
    m_first, m_best = manipulability(iiwa7, first.q), manipulability(iiwa7, best.q)
    assert (m_best >= m_first - 1e-12).float().mean() >= 0.9
    # the measure itself: sqrt(det(J J^T)) of the full Jacobian, numpy and torch alike
    jac = iiwa7.jacobian(q[:3])
    ref = torch.linalg.det(jac @ jac.transpose(1, 2)).sqrt()
    torch.testing.assert_close(manipulability(iiwa7, q[:3]), ref)
    np.testing.assert_allclose(manipulability(iiwa7, q[:3].numpy()), ref.numpy())
    vals = objective_values("manipulability", iiwa7, q[:4].reshape(2, 2, 7), None, None)
    torch.testing.assert_close(vals, -manipulability(iiwa7, q[:4]).reshape(2, 2))


def test_n_solutions_are_distinct_solved_and_nan_padded(iiwa7):
    _, poses = _poses(iiwa7, 20, 6)
    res = ikml.solve(poses, method="lm", n_solutions=6, min_distance_rad=0.2)
    cands = res.solutions
    assert cands.shape == (20, 6, 7)
    found = ~torch.isnan(cands[..., 0])
    assert found[:, 0].all() and found.sum(1).float().mean() >= 3
    # found slots lead; each found one solves its target and is distinct from the others
    assert not (~found[:, :-1] & found[:, 1:]).any()
    problem = IKProblem(iiwa7, poses)
    for k in range(6):
        rows = found[:, k]
        sub = problem.rows(rows).result(cands[rows, k])
        assert sub.success.all()
    for i in range(20):
        sols = cands[i, found[i]]
        gaps = (sols[:, None] - sols[None]).abs().amax(dim=2)
        off = gaps[~torch.eye(len(sols), dtype=torch.bool)]
        assert (off > 0.2).all()
    # a target nobody can reach has no solution: all NaN, and success says so
    far = poses[:1].clone()
    far[:, :3, 3] = 5.0
    none = ikml.solve(far, method="lm", n_solutions=3, retries=[])
    assert torch.isnan(none.solutions).all() and not none.success.any()


def test_objectives_through_ik_equal_solve_bit_for_bit(iiwa7):
    q, poses = _poses(iiwa7, 12, 7)
    near = iiwa7.clamp(q + 0.2)
    ik = ikml.IK("lm", objective="closest")
    out = ik(poses.numpy(), q_current=near.numpy(), seed=torch.Generator().manual_seed(1))
    solver = ObjectiveSolver(LevenbergMarquardt(), "closest")
    ref = solver.solve(IKProblem(iiwa7, poses), generator=torch.Generator().manual_seed(1),
                       q_current=near)  # fmt: skip
    np.testing.assert_array_equal(out.q, ref.q.numpy())
    np.testing.assert_array_equal(out.success, ref.success.numpy())
    many = ikml.IK("lm", n_solutions=4)(poses.numpy())
    assert many.solutions.shape == (12, 4, 7)


def _smooth_paths(robot, p: int, t: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    qa = robot.sample_q(p, g)
    qb = robot.clamp(qa + 0.6 * torch.randn(p, robot.dof, generator=g, dtype=torch.float64))
    s = torch.linspace(0, 1, t, dtype=torch.float64)[None, :, None]
    q = qa[:, None] + (qb - qa)[:, None] * (s * s * (3 - 2 * s))
    return qa, q, robot.fk_pose(q.reshape(-1, robot.dof)).reshape(p, t, 4, 4)


def test_paths_follow_their_branch_and_report_every_flip(iiwa7):
    q0, _, poses = _smooth_paths(iiwa7, 20, 40, 8)
    res = ikml.solve_path(poses, q0, method="lm", max_step_rad=0.3)
    assert res.q.shape == (20, 40, 7) and res.flips.shape == (20, 39)
    assert res.success.float().mean() == 1.0
    # no silent flip: every step the result takes over the bound is flagged, and only those
    steps = (res.q[:, 1:] - res.q[:, :-1]).abs().amax(dim=2)
    torch.testing.assert_close(res.step_rad, steps)
    assert torch.equal(res.flips, steps > 0.3)
    assert res.solved.float().mean() >= 0.9
    # a tight bound: the same motion now breaks it somewhere, and says so
    tight = ikml.solve_path(poses[:5], q0[:5], max_step_rad=1e-4, branches=0)
    assert tight.flips.any() and not tight.solved.any()


def test_one_path_and_its_errors(iiwa7):
    q0, _, poses = _smooth_paths(iiwa7, 1, 15, 9)
    res = ikml.solve_path(poses[0], q0[0], max_step_rad=0.3)
    assert res.q.shape == (15, 7) and res.flips.shape == (14,) and res.solved.ndim == 0
    torch.testing.assert_close(res.q[0], q0[0], atol=1e-3, rtol=0)  # it starts where the arm is
    with pytest.raises(ValueError, match="q0 must be"):
        ikml.solve_path(poses, torch.zeros(3, 7))
    with pytest.raises(ValueError, match="max_step_rad must be a positive number"):
        ikml.solve_path(poses[0], q0[0], max_step_rad=0)
    with pytest.raises(ValueError, match="targets must be"):
        ikml.solve_path(torch.zeros(4), q0[0])
    # a built solver works as the method, the same as its name
    built = ikml.solve_path(poses[0], q0[0], method=LevenbergMarquardt(), max_step_rad=0.3)
    torch.testing.assert_close(built.q, res.q)
    with pytest.raises(ValueError, match="need a method name"):
        ikml.solve_path(poses[0], q0[0], method=LevenbergMarquardt(), max_iters=3)
