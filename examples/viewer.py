"""The viewer: live IK in the browser (viser), solved by LM as the gizmo is dragged, and a
circle through the target solved as a path and replayed (the "Path through the target" panel).

Usage: python examples/viewer.py [--port 8080] [--no-serve]

``--no-serve`` (or IKML_EXAMPLES_NO_SERVE=1 in the environment, as the tests set) builds the
viewer, solves one target and one path, prints what they show and exits instead of serving until
Ctrl-C.
Needs ``pip install -e '.[view]'``.
"""

import argparse
import os
import time

import numpy as np

import ikml
from ikml.view import IKViewer

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--port", type=int, default=8080, help="0: any free port")
parser.add_argument("--no-serve", action="store_true", help="build, solve once, exit")
args = parser.parse_args()
serve = not (args.no_serve or os.environ.get("IKML_EXAMPLES_NO_SERVE"))

robot = ikml.load_robot("iiwa7")
viewer = IKViewer(robot, ikml.get_solver("lm"), port=args.port if serve else 0)
try:
    sol = viewer.set_target(np.array([0.45, 0.10, -0.35]))  # [m]: this arm hangs below its base
    print(f"viewer at {viewer.url}: target reached {sol.success}, error {sol.err_mm:.3g} mm, "
          f"{sol.iterations} iterations")  # fmt: skip
    # a 10 cm circle through the target, each waypoint warm-started from the previous one
    path = viewer.plan_path("circle", size_m=0.1, n_waypoints=60)
    shown = viewer.replay(fps=30.0 if serve else 1000.0)
    print(f"path: {int(path.success.sum())}/60 waypoints solved, {int(path.flips.sum())} flips, "
          f"replayed {shown} waypoints")  # fmt: skip
    while serve:  # drag the gizmo in the browser; Ctrl-C stops
        time.sleep(1.0)
except KeyboardInterrupt:
    pass
finally:
    viewer.close()
