"""Every solution: up to 8 distinct joint vectors per full pose of the Panda (distinct = farther
apart than min_distance_rad in some joint), and how far they spread along the arm's self-motion.

Usage: python examples/all_solutions.py [--n 100] [--k 8]
"""

import argparse

import torch

import ikml

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--n", type=int, default=100, help="targets")
parser.add_argument("--k", type=int, default=8, help="solutions asked per target")
args = parser.parse_args()

robot = ikml.load_robot("panda")
poses = robot.fk_pose(robot.sample_q(args.n, torch.Generator().manual_seed(0)))  # (n, 4, 4)
res = ikml.solve(poses, method="lm", robot="panda", n_solutions=args.k, min_distance_rad=0.1)
cand = res.solutions  # (n, k, 7) [rad], NaN rows where fewer were found
found = (~torch.isnan(cand).any(dim=2)).sum(dim=1)  # (n,)
print(f"solutions per target: mean {found.double().mean():.2f} of {args.k}, "
      f"min {int(found.min())}, max {int(found.max())}")  # fmt: skip

# each is a solution: FK of every found row reaches its pose
rows = ~torch.isnan(cand).any(dim=2)  # (n, k)
err_m, rot_rad = ikml.IKProblem(robot, poses[:, None].expand(-1, args.k, 4, 4)[rows]).errors(
    cand[rows]
)
# (the default tolerances: 1 mm and 1 deg)
print(f"worst error over all found: {err_m.max() * 1e3:.3g} mm, {rot_rad.max().rad2deg():.3g} deg")

# the spread of joint 3 (the Panda's upper-arm roll: the elbow's swivel) over each target's
# solutions, where it has several
q3 = cand[..., 2]
span = torch.where(rows, q3, -torch.inf).amax(1) - torch.where(rows, q3, torch.inf).amin(1)
print(f"median spread of joint 3 over a target's solutions: {span[found > 1].median():.2f} rad")
