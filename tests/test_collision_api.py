"""Collision-aware IK through the API: `ikml.solve`, `ikml.IK`, `solver.solve`, objectives,
`n_solutions` and paths keep every claimed success free of the world and of the arm itself
(re-checked by the torch twin of the scene), and nothing changes without a scene. On the
iiwa7 with its capsule model (conf/collision/iiwa7_std.yaml) and the table_shelf scene."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import ikml
from ikml.collision.pack import collision_scene

MARGIN = 0.005


@pytest.fixture(scope="module")
def robot():
    return ikml.load_robot("iiwa7_std")


@pytest.fixture(scope="module")
def scene(robot):
    return collision_scene(robot, robot, "table_shelf", True, MARGIN)


@pytest.fixture(scope="module")
def free_targets(robot, scene):
    """Pose targets with a collision-free witness (FK of free configurations)."""
    q = robot.sample_q(4000, torch.Generator().manual_seed(0))
    q = q[scene.min_distances(q) >= MARGIN + 0.01][:200]
    assert len(q) == 200
    return q, robot.fk_pose(q)


def _recheck(scene, res) -> np.ndarray:
    d = scene.min_distances(res.q.double()).numpy()
    np.testing.assert_allclose(res.min_distance_m.numpy(), d, atol=1e-12)
    assert (res.collision_free.numpy() == (d >= MARGIN)).all()
    return d


def test_lm_answers_are_collision_free_and_plain_lm_collides(robot, scene, free_targets):
    _, poses = free_targets
    res = ikml.solve(poses, method="lm", robot=robot, world="table_shelf", self_collision=True,
                     collision_margin_m=MARGIN, seed=1)  # fmt: skip
    d = _recheck(scene, res)
    ok = res.success.numpy()
    assert ok.mean() >= 0.97
    assert (d[ok] >= MARGIN).all()
    plain = ikml.solve(poses, method="lm", robot=robot, seed=1)
    assert plain.min_distance_m is None and plain.collision_free is None
    d_plain = scene.min_distances(plain.q).numpy()
    assert (d_plain[plain.success.numpy()] < MARGIN).sum() >= 1  # the scene matters


def test_ik_and_solve_agree_bit_for_bit_with_a_scene(robot, free_targets):
    _, poses = free_targets
    kw = {"world": "table_shelf", "self_collision": True, "collision_margin_m": MARGIN}
    want = ikml.solve(poses[:20], method="lm", robot=robot, seed=3, **kw)
    ik = ikml.IK("lm", robot=robot, **kw)
    # a generator in solve's state gives solve's draws (an int seed: a cheaper stream)
    got = ik(poses[:20].numpy(), seed=torch.Generator().manual_seed(3))
    np.testing.assert_array_equal(got.q, want.q.numpy())
    np.testing.assert_array_equal(got.success, want.success.numpy())
    np.testing.assert_array_equal(got.min_distance_m, want.min_distance_m.numpy())


@pytest.mark.parametrize("options", [{"method": "lm", "backend": "torch"}, {"method": "nr"},
                                     {"method": "dtnr_free"}])  # fmt: skip
def test_every_method_claims_only_free_successes(robot, scene, free_targets, options):
    _, poses = free_targets
    options = dict(options)
    if options["method"] == "dtnr_free":  # a metaheuristic: judged, not steered
        options = {"method": "de", "max_iters": 30}
        targets = poses[:10, :3, 3]
    else:
        targets = poses[:60]
    res = ikml.solve(targets, robot=robot, world="table_shelf", self_collision=True,
                     collision_margin_m=MARGIN, seed=2, **options)  # fmt: skip
    d = _recheck(scene, res)
    assert (d[res.success.numpy()] >= MARGIN).all()


def test_objectives_and_every_solution_keep_to_the_scene(robot, scene, free_targets):
    q_true, poses = free_targets
    kw = {"world": "table_shelf", "self_collision": True, "collision_margin_m": MARGIN}
    res = ikml.solve(poses[:30], method="lm", robot=robot, objective="closest",
                     q_current=q_true[:30], seed=4, **kw)  # fmt: skip
    d = _recheck(scene, res)
    assert res.success.double().mean() >= 0.9 and (d[res.success.numpy()] >= MARGIN).all()
    many = ikml.solve(poses[:10], method="lm", robot=robot, n_solutions=4, seed=5, **kw)
    cands = many.solutions.reshape(-1, robot.dof)
    cands = cands[~torch.isnan(cands).any(dim=1)]
    assert len(cands) >= 10
    assert bool((scene.min_distances(cands) >= MARGIN).all())


def test_paths_flag_waypoints_that_collide(robot, scene, free_targets):
    q_true, _ = free_targets
    # a straight joint-space walk between two free configurations: its waypoints' poses
    walk = torch.stack([q_true[0] + t * (q_true[1] - q_true[0]) for t in np.linspace(0, 1, 8)])
    poses = robot.fk_pose(walk)
    res = ikml.solve_path(poses, q_true[0], method="lm", robot=robot, world="table_shelf",
                          self_collision=True, collision_margin_m=MARGIN)  # fmt: skip
    d = scene.min_distances(res.q.double()).numpy()
    assert (d[res.success.numpy()] >= MARGIN).all()


def test_nothing_changes_without_a_scene(robot, free_targets):
    _, poses = free_targets
    a = ikml.solve(poses[:20], method="lm", robot=robot, seed=6)
    b = ikml.solve(poses[:20], method="lm", robot=robot, seed=6, world=None,
                   self_collision=False)  # fmt: skip
    np.testing.assert_array_equal(a.q.numpy(), b.q.numpy())
    assert b.min_distance_m is None


def test_bad_collision_options_are_named(robot, free_targets):
    _, poses = free_targets
    with pytest.raises(ValueError, match="self_collision"):
        ikml.solve(poses[:2], robot=robot, self_collision="yes")
    with pytest.raises(ValueError, match="collision_margin_m"):
        ikml.solve(poses[:2], robot=robot, world="table_shelf", collision_margin_m=math.nan)
    with pytest.raises(ValueError, match="unknown world 'kitchen'"):
        ikml.solve(poses[:2], robot=robot, world="kitchen")
    with pytest.raises(ValueError, match="world"):
        ikml.solve(poses[:2], robot=robot, world="../robot/panda")


def test_learned_hypotheses_are_ranked_collision_free_first(robot, scene):
    from ikml.kernels.chain import rank_candidates

    # per target four hypotheses: its colliding witness, exact (converged, colliding), and
    # three far ones of which some are free; the exact one must never rank first
    q = robot.sample_q(3000, torch.Generator().manual_seed(8))
    d = scene.min_distances(q)
    hit = q[d < -0.01][:50]
    cands = torch.stack([hit, *robot.sample_q(150, torch.Generator().manual_seed(9))
                        .reshape(3, 50, 7)], dim=1)  # fmt: skip
    targets = robot.fk(hit).numpy()
    pre, post, limits = robot.kernel_chain()
    args = (0, np.ascontiguousarray(cands.numpy()), targets, np.array([0.0, 0.0, 1.0]), pre,
            post, limits, 1e-3, 0.01, 0.5)  # fmt: skip
    plain, _, _, ok_plain = rank_candidates(*args)
    aware, _, _, ok = rank_candidates(*args, collisions=scene.kernel())
    np.testing.assert_array_equal(plain[:, 0], hit.numpy())  # without: the witness first
    assert ok_plain[:, 0].all() and not ok.any()  # with: the witness collides, nothing solves
    free = scene.min_distances(torch.from_numpy(aware.reshape(-1, 7))).numpy().reshape(50, 4)
    # colliding candidates rank after every free one of their target, whatever its error
    first_hit = np.argmax(free < MARGIN, axis=1)
    for i in range(50):
        if (free[i] < MARGIN).any():
            assert (free[i, first_hit[i] :] < MARGIN).all()
