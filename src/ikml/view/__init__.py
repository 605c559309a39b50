"""`python -m ikml.view hybrid=<name>` or `solver=<name>`: drag an IK target in the browser and
watch the arm follow, solved live by the chosen method (viser; ``pip install 'ikml[view]'``).

Examples:
    python -m ikml.view solver=lm                          # http://127.0.0.1:8080
    python -m ikml.view hybrid=dtnr data=small             # learned seed shown faded
    python -m ikml.view solver=lm view.full_pose=true view.port=8081
    python -m ikml.view solver=lm view.screenshot=docs/viewer.png   # headless PNG, then exit
    python -m ikml.view solver=lm view.world=table_shelf view.self_collision=true

The arm is drawn from its pytorch-kinematics chain: a capsule between consecutive link origins,
a small frame per link, and the URDF's mesh visuals when it has them and they load. The target is
a transform gizmo (translation only, or translation and rotation with ``view.full_pose=true``);
every drag solves the new target with the configured solver (drags arriving during a solve are
merged into the next one). A pipeline's first stage (the learned predictor of a hybrid) is drawn
faded beside the refined solution. A target the solver cannot reach keeps its best effort,
drawn in red with a line to the target. The joint sliders show q within the limits and move the
arm directly (the target follows the flange). "Path through the target" solves a circle or a
line through the target with `ikml.solve_path` from the shown solution, draws it (red where a
waypoint failed or a step was flagged a flip) and replays the arm along it.

Collision-aware (``view.world=table_shelf``, a scene of ``conf/world``, or a YAML path;
``view.self_collision=true``; ``view.collision_margin_m``): the obstacles are drawn, every solve
and path keeps the arm clear of them, links in collision are drawn red, the status shows the
solution's min distance, and "collision spheres" shows the robot's spheres following the arm.

Paths are solved by `ikml.solve_path` with the viewer's own solver, as the command line built
it (``solver=lm solver.max_iters=5`` holds for its paths too).

Modules: `app` (`IKViewer`, composed of the parts below), `server` (the viser server, the host
check, the camera), `gui` (the page: the scene's drawings and the GUI panel, and how they show a
solution), `solving` (`ViewSolution`, solving a target, the solver thread), `paths` (the paths
through the target: waypoints, solve, drawing, playback), `scene` (the palette, the arm drawing,
point clouds, obstacles, collision spheres), `meshes` (URDF visuals), `stage` (options,
`build_viewer`, the entry point; ``__main__`` runs it).
"""

from ikml.view.app import IKViewer
from ikml.view.paths import PATH_SHAPES, path_targets
from ikml.view.scene import ARM_RGB, BEST_EFFORT_RGB, COLLISION_RGB, SEED_RGB
from ikml.view.server import check_host
from ikml.view.solving import ViewSolution
from ikml.view.stage import build_viewer, main, validate, view_world

__all__ = [
    "ARM_RGB",
    "BEST_EFFORT_RGB",
    "COLLISION_RGB",
    "PATH_SHAPES",
    "SEED_RGB",
    "IKViewer",
    "ViewSolution",
    "build_viewer",
    "check_host",
    "main",
    "path_targets",
    "validate",
    "view_world",
]
