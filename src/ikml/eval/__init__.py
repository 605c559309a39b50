"""`python -m ikml.eval hybrid=<name>` or `solver=<name>`: the paper's protocol, Table 5.

The paper (section III.B.3): 100 random targets from the workspace sphere, the same for every
method, success = error < 1 mm. Per-target mode times each target alone, as the paper did;
``eval.batch=true`` solves all targets in one batched call and reports throughput. Sphere targets
that even a strong reference solve cannot reach are counted (``n_unreachable``): they fail for every
method alike.

``eval.targets=pose`` (or ``axis``) runs the same protocol on full flange poses (B, 4, 4) (or
position + tool-axis direction, (B, 6)) of joint vectors uniform within the limits; success then
also needs the rotation error below ``eval.rot_tol_deg``, and the rows carry rotation columns.

``eval.objective=closest|posture|manipulability`` ranks several refined hypotheses per target by
that objective (`ikml.solvers.ranked`); ``closest`` measures against ``q_current``, a strong
reference solve's answer plus Gaussian noise of ``eval.noise_rad`` (clamped into the limits): a
configuration near the target's solution set, as an arm's current joints are. ``eval.n_solutions
=K`` asks for K distinct solutions per target. The rows gain the columns that apply
(`ikml.tables.table5.objective_columns`).

``eval.targets=path`` is the path protocol: ``eval.n_targets`` smooth random paths of
``eval.path.n_waypoints`` waypoints (FK of `sample_joint_paths`, so every path has a solution),
solved by `ikml.solve_path` with the run's built solver from each path's first joints; a path
succeeds when every waypoint is solved, no step is flagged a flip, and every step is within
``eval.path.max_step_rad`` (`ikml.tables.table5.path_columns`).

``eval.label=NAME`` files the row under ``method`` = NAME (runs of one method with different
labels keep a row each); ``method_name`` always holds the method's own name.

Modules: `stage` (options, the run, what it writes), `objective` (``eval.objective`` applied
to the built solver), `targets` (the target protocol: sampling, the reference solve, the
reachable set), `trajectory` (the path protocol), `timing` (per-target and batched timed
solves); ``__main__`` runs the stage.
"""

import hydra
from omegaconf import DictConfig

from ikml.eval.stage import EVAL_TARGETS, evaluate, run_stage, validate
from ikml.eval.targets import eval_scene, reference_reachable, reference_solve
from ikml.eval.trajectory import sample_joint_paths
from ikml.registry import conf_dir

__all__ = [
    "EVAL_TARGETS",
    "eval_scene",
    "evaluate",
    "main",
    "reference_reachable",
    "reference_solve",
    "sample_joint_paths",
    "validate",
]


# decorated here, not in `stage`: Hydra names the job, and its log (eval.log), after the
# module that defines the decorated function
@hydra.main(config_path=str(conf_dir()), config_name="eval", version_base="1.3")
def main(cfg: DictConfig) -> float:
    """The eval stage's Hydra entry point (``python -m ikml.eval ...``): `stage.run_stage`."""
    return run_stage(cfg)
