"""The collision scene in the compiled kernel: its distances against the torch twin, its hinge
rows against finite differences, and the LM loop that keeps every answer free of the world and
of the arm itself. On the paper's iiwa7 with hand-made capsule spheres (no URDF needed)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

import ikml
from ikml.collision.model import Body
from ikml.collision.pack import Scene
from ikml.collision.world import World
from ikml.kernels.chain import collision_rows, min_distances
from ikml.kernels.newton import solve_batch

F64 = torch.float64


def _arm_bodies(robot, radius=0.06):
    """Spheres along the segment from each frame's origin to the next one's (in the next
    frame), so consecutive joints are joined: a stick arm of capsules."""
    q0 = torch.zeros(1, robot.dof, dtype=F64)
    poses = robot.chain.forward_kinematics(q0, end_only=False)
    names = [f.name for f in robot.chain._serial_frames]
    bodies = []
    for a, b in itertools.pairwise(names):
        ta, tb = poses[a].get_matrix()[0].numpy(), poses[b].get_matrix()[0].numpy()
        rel = np.linalg.solve(tb, ta)[:3, 3]  # a's origin in b's frame
        n = max(2, int(np.linalg.norm(rel) / (radius / 2)) + 1)
        centers = np.linspace(rel, np.zeros(3), n)
        bodies.append(Body(b, b, centers, np.full(n, radius), False, np.eye(4)))
    bodies.insert(0, Body(names[0], names[0], np.zeros((1, 3)), np.array([0.08]), True,
                          np.eye(4)))  # fmt: skip
    return bodies


@pytest.fixture(scope="module")
def iiwa():
    return ikml.load_robot("iiwa7_std")


@pytest.fixture(scope="module")
def scene(iiwa):
    bodies = _arm_bodies(iiwa)
    # self pairs: bodies two or more apart along the chain
    pairs = [(i, j) for i in range(len(bodies)) for j in range(i + 3, len(bodies))]
    world = World(
        boxes=[{"center": (0.55, 0.0, 0.4), "size": (0.2, 0.6, 0.05), "rpy": (0.0, 0.2, 0.3)}],
        spheres=[{"center": (-0.4, 0.3, 0.7), "radius": 0.1}],
        capsules=[{"a": (0.0, -0.6, 0.2), "b": (0.3, -0.5, 0.9), "radius": 0.05}],
    )
    return Scene(iiwa, bodies, np.array(pairs), world, margin_m=0.005, activation_m=0.02)


def test_kernel_distances_match_the_torch_twin(iiwa, scene):
    q = iiwa.sample_q(300, torch.Generator().manual_seed(0))
    pre, post, _ = iiwa.kernel_chain()
    cgeo, cpairs = scene.kernel()
    got = min_distances(q.numpy(), pre, post, cgeo, cpairs)
    want = scene.min_distances(q).numpy()
    np.testing.assert_allclose(got, want, atol=1e-12)
    assert (want < 0).any() and (want > 0).any()  # both kinds occur: the check can fail


def test_the_world_alone_and_the_arm_alone(iiwa, scene):
    q = iiwa.sample_q(100, torch.Generator().manual_seed(1))
    alone = Scene(iiwa, scene.bodies, np.zeros((0, 2)), scene.world)
    selfish = Scene(iiwa, scene.bodies, scene.pairs, None)
    both = scene.min_distances(q)
    torch.testing.assert_close(torch.minimum(alone.min_distances(q), selfish.min_distances(q)),
                               both)  # fmt: skip
    assert bool(torch.isinf(Scene(iiwa, scene.bodies, np.zeros((0, 2))).min_distances(q)).all())


def test_hinge_rows_are_the_gradient_of_the_distance(iiwa):
    # one sphere on the flange against one sphere obstacle: a single row g = w ∂d/∂q
    body = Body("flange", "flange", np.array([[0.0, 0.02, 0.05]]), np.array([0.03]), False,
                np.eye(4))  # fmt: skip
    q = torch.tensor([[0.3, 0.5, -0.2, -1.2, 0.4, 0.9, 0.1]], dtype=F64)
    c = Scene(iiwa, [body], np.zeros((0, 2))).sphere_centers(q)[0][0, 0].numpy()
    pre, post, _ = iiwa.kernel_chain()
    for gap, pushes in ((0.045, True), (0.06, False)):  # 5 mm deep; 10 mm clear
        world = World(spheres=[{"center": tuple(c + np.array([gap, 0.0, 0.0])), "radius": 0.02}])
        sc = Scene(iiwa, [body], np.zeros((0, 2)), world, margin_m=0.0, activation_m=0.05,
                   weight=2.0)  # fmt: skip
        cgeo, cpairs = sc.kernel()
        dmin, used, hc, rc = collision_rows(q[0].numpy(), pre, post, cgeo, cpairs)
        assert used == 1
        assert math.isclose(dmin, gap - 0.05, abs_tol=1e-12)
        h = 1e-7
        fd = np.empty(7)
        for j in range(7):
            dq = torch.zeros(1, 7, dtype=F64)
            dq[0, j] = h
            fd[j] = float(sc.min_distances(q + dq) - sc.min_distances(q - dq)) / (2 * h)
        g = 2.0 * fd
        np.testing.assert_allclose(hc, np.outer(g, g), atol=1e-9)
        # below the margin (+1 mm) the row pushes out, e = w (1 mm - d); clear of it, it only
        # holds the distance (e = 0): it never pulls the pose away from its target
        e = 2.0 * max(0.001 - dmin, 0.0)
        np.testing.assert_allclose(rc, g * e, atol=1e-9)
        assert (np.abs(rc).max() > 0) == pushes


def _free_targets(iiwa, scene, n, seed):
    """Pose targets with a collision-free witness: FK of free configurations."""
    q = iiwa.sample_q(20 * n, torch.Generator().manual_seed(seed))
    free = scene.min_distances(q) >= scene.margin_m + 0.01
    q = q[free][:n]
    return q, iiwa.fk_pose(q)


def test_lm_answers_are_collision_free_where_plain_lm_collides(iiwa, scene):
    _, poses = _free_targets(iiwa, scene, 300, 2)
    pre, post, limits = iiwa.kernel_chain()
    targets = np.ascontiguousarray(poses.numpy()[:, :3, :].reshape(-1, 12))
    fparams = np.array([1e-3, 0.01, 0.5, 1e-6, 1.0, 0.0, 1e-9, 0.0])
    no_seeds = np.zeros((len(targets), 0, 7))
    common = (1, targets, np.array([0.0, 0.0, 1.0]), no_seeds, 1, pre, post, limits,
              np.arange(7), 100, np.array([4, 16, 64]), fparams, 7, False)  # fmt: skip
    plain = solve_batch(*common)
    aware = solve_batch(*common, collisions=scene.kernel())
    d_plain = scene.min_distances(torch.from_numpy(plain["q"])).numpy()
    d_aware = scene.min_distances(torch.from_numpy(aware["q"])).numpy()
    # the scene matters: plain LM puts some answers into collision
    assert (d_plain[plain["success"]] < scene.margin_m).mean() > 0.02
    # collision-aware: solved as often, and every success keeps the margin (torch twin)
    assert aware["success"].mean() >= 0.99
    assert (d_aware[aware["success"]] >= scene.margin_m - 1e-12).all()
    np.testing.assert_allclose(aware["min_distance_m"], d_aware, atol=1e-12)
    # and without a scene nothing changed: the collision-free loop, bit for bit
    assert np.isinf(plain["min_distance_m"]).all()
    again = solve_batch(*common, collisions=Scene(iiwa, scene.bodies, np.zeros((0, 2))).kernel())
    np.testing.assert_array_equal(again["q"], plain["q"])
