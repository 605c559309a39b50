"""A path: a circle of full poses traced by the Panda's flange, each waypoint warm-started from
the previous one; steps over ``max_step_rad`` (a branch flip, a jump) are flagged, not taken.

Usage: python examples/path.py [--waypoints 100] [--radius-m 0.1] [--paths 50]
"""

import argparse
import math

import torch

import ikml
from ikml.eval import sample_joint_paths

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--waypoints", type=int, default=100)
parser.add_argument("--radius-m", type=float, default=0.1)
parser.add_argument("--paths", type=int, default=50, help="random smooth paths, batched")
args = parser.parse_args()

robot = ikml.load_robot("panda")
q0 = torch.tensor([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8], dtype=torch.float64)  # [rad]
start = robot.fk_pose(q0[None])[0]  # (4, 4): the circle keeps this orientation
angle = torch.linspace(0, 2 * math.pi, args.waypoints, dtype=torch.float64)
circle = start.repeat(args.waypoints, 1, 1)  # (T, 4, 4)
# a circle in the flange's y-z plane through the start pose
circle[:, 1, 3] += args.radius_m * torch.sin(angle)
circle[:, 2, 3] += args.radius_m * (1 - torch.cos(angle))

ikml.solve_path(circle[:2], q0, method="lm", robot="panda")  # loads the kernel: untimed
path = ikml.solve_path(circle, q0, method="lm", robot="panda", max_step_rad=0.3)
print(f"circle: {int(path.success.sum())}/{args.waypoints} waypoints solved, "
      f"{int(path.flips.sum())} flips, largest step {path.step_rad.max():.3f} rad, "
      f"{path.time_s * 1e3:.1f} ms")  # fmt: skip

# many paths at once: FK of smooth random joint-space curves, (P, T, 4, 4) with q0 (P, n)
q_paths = sample_joint_paths(robot, args.paths, args.waypoints, torch.Generator().manual_seed(0))
targets = robot.fk_pose(q_paths.reshape(-1, robot.dof)).reshape(args.paths, args.waypoints, 4, 4)
paths = ikml.solve_path(targets, q_paths[:, 0], method="lm", robot="panda", max_step_rad=0.3)
complete = paths.success.all(dim=1) & ~paths.flips.any(dim=1)
print(f"{args.paths} random paths: {int(complete.sum())} solved completely, "
      f"{paths.time_s / paths.success.numel() * 1e6:.1f} us per waypoint")  # fmt: skip
