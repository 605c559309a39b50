"""The closest solution: a warm start from the current joints, and the solution of a full pose
nearest to them (TRAC-IK's Distance), against the first solution found from random seeds.

Usage: python examples/closest.py [--n 200] [--noise-rad 0.3]
"""

import argparse

import numpy as np
import torch

import ikml

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--n", type=int, default=200, help="targets")
parser.add_argument("--noise-rad", type=float, default=0.3, help="q_current = q + N(0, s)")
args = parser.parse_args()

robot = ikml.load_robot("panda")
gen = torch.Generator().manual_seed(0)
q_true = robot.sample_q(args.n, gen)  # (n, 7) [rad]
poses = robot.fk_pose(q_true)  # (n, 4, 4)
# where the arm is now: near one solution of the target, not on it
noise = args.noise_rad * torch.randn(q_true.shape, generator=gen, dtype=torch.float64)
q_now = robot.clamp(q_true + noise)

# speed without q_current starts anywhere; with it, q_current is the first seed (a warm start);
# closest also ranks hypotheses by their distance to it
runs = {
    "random": {"objective": "speed"},
    "warm": {"objective": "speed", "q_current": q_now},
    "closest": {"objective": "closest", "q_current": q_now},
}
for label, kw in runs.items():
    res = ikml.solve(poses, method="lm", robot="panda", **kw)
    dist_rad = torch.linalg.norm(res.q - q_now, dim=1)  # joint distance, unit weights
    print(f"{label:8s} success {res.success_rate:.3f}, "
          f"median distance to q_current {dist_rad.median():.3f} rad")  # fmt: skip

# one target at a time, as a control loop calls it
ik = ikml.IK("lm", robot="panda", objective="closest")
out = ik(poses[:1].numpy(), q_current=q_now[:1].numpy())
print(f"ikml.IK closest: success {bool(out.success[0])}, "
      f"step {np.abs(out.q[0] - q_now[0].numpy()).max():.3f} rad from q_current")  # fmt: skip
