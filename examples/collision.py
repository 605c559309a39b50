"""Collision-aware IK: targets in the table_shelf scene solved by plain lm and by lm that keeps
the arm off the world and off itself (its sphere model), side by side.

The Panda to its hand's TCP (hand and fingers in the collision model) when example-robot-data
is installed, else the iiwa7 (standard twists: capsules of conf/collision/, no extra needed).
The targets are poses of configurations the sphere model finds collision-free, so each has a
free solution; plain lm finds a solution, not always a free one.

Usage: python examples/collision.py [--n 200] [--robot auto|panda|iiwa7_std]
"""

import argparse
import importlib.metadata
import time

import numpy as np
import torch

import ikml
from ikml.collision.pack import collision_scene

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--n", type=int, default=200, help="targets")
parser.add_argument("--robot", default="auto", choices=["auto", "panda", "iiwa7_std"])
args = parser.parse_args()

name = args.robot
if name == "auto":
    try:
        importlib.metadata.version("example-robot-data")
        name = "panda"
    except importlib.metadata.PackageNotFoundError:
        name = "iiwa7_std"
if name == "panda":  # to panda_hand_tcp: the hand and the (closed) fingers are collision bodies
    robot = ikml.robot.from_package_urdf(
        "example-robot-data", "panda_description/urdf/panda.urdf", "panda_hand_tcp",
        name="panda_tcp", root_link="panda_link0",
    )  # fmt: skip
else:
    robot = ikml.load_robot("iiwa7_std")
world = "table_shelf"  # conf/world/table_shelf.yaml: a table, a shelf, a wall, two boxes

# the sphere model's check (the one the solver keeps): min signed distance per configuration [m]
scene = collision_scene(robot, robot, world, True, 0.0)
gen = torch.Generator().manual_seed(0)
q = robot.sample_q(4 * args.n, gen).numpy()
q_free = q[scene.host_distances(q) >= 0][: args.n]  # every target has a collision-free witness
poses = robot.fk_pose(torch.as_tensor(q_free))
print(f"{robot.name} in {world}: {len(poses)} targets from collision-free configurations")

for label, kw in (("plain lm", {}), ("aware lm", {"world": world, "self_collision": True})):
    ikml.solve(poses[:4], method="lm", robot=robot, **kw)  # warm: kernels and the scene
    t0 = time.perf_counter()
    res = ikml.solve(poses, method="lm", robot=robot, **kw)
    us = (time.perf_counter() - t0) / len(poses) * 1e6
    reached = res.err_mm.numpy() < 1.0
    dist = scene.host_distances(res.q.double().numpy())  # the same check for both
    ok = res.success.numpy()
    colliding = float((ok & (dist < 0)).sum() / max(ok.sum(), 1))
    print(f"{label}: success {res.success_rate:.3f}, colliding {colliding:.3f} of its successes, "
          f"min distance p50 {np.median(dist[reached]) * 1e3:.1f} mm, "
          f"{us:.0f} us/target batched")  # fmt: skip

# one target per call (a control loop): the scene is built once, in the constructor
ik = ikml.IK("lm", robot=robot, world=world, self_collision=True)
out = ik(poses[:1].numpy())
t0 = time.perf_counter()
for i in range(min(50, len(poses))):
    out = ik(poses[i : i + 1].numpy(), seed=i)
us = (time.perf_counter() - t0) / min(50, len(poses)) * 1e6
print(f"ikml.IK aware: success {bool(out.success[0])}, collision_free "
      f"{bool(out.collision_free[0])}, min distance {out.min_distance_m[0] * 1e3:.1f} mm, "
      f"{us:.0f} us a call")  # fmt: skip
