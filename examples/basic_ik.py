"""Basic IK: positions and full poses of the paper's iiwa7, one batch and one target at a time.

python examples/basic_ik.py [--n 1000]
"""

import argparse

import numpy as np
import torch

import ikml

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--n", type=int, default=1000, help="targets per batch")
args = parser.parse_args()

robot = ikml.load_robot("iiwa7")
gen = torch.Generator().manual_seed(0)  # every random draw through one explicit generator
q_true = robot.sample_q(args.n, gen)  # (n, 7) [rad], uniform within the limits

# positions (n, 3) [m]: the paper's problem; success = error < 1 mm and inside the limits
res = ikml.solve(robot.fk(q_true), method="lm")
print(f"positions: success {res.success_rate:.3f}, median error {res.err_mm.median():.2e} mm")

# full flange poses (n, 4, 4): success also needs the rotation error below rot_tol_deg
res = ikml.solve(robot.fk_pose(q_true), method="lm", rot_tol_deg=0.5)
print(f"poses: success {res.success_rate:.3f}, median rotation error "
      f"{res.rot_err_deg.median():.2e} deg")  # fmt: skip

# one target per call (a control loop): ikml.IK binds the method and robot once, takes numpy
ik = ikml.IK("lm", robot="iiwa7")
out = ik(np.array([[0.45, 0.10, 0.55]]))
print(f"single target: success {bool(out.success[0])}, q = {np.round(out.q[0], 3).tolist()} rad")
