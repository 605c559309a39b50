# knn_pose's 8 nearest rows of a full pose, ranked by FK pose error, refined by LM in full-pose mode
# (position + orientation residual) one at a time, best first (seed_round_iters steps each); random
# restarts only where none converges. Pose targets (B, 4, 4) only.
# hybrid.stages.1.seeds_per_round=8 refines all eight in lockstep.
defaults:
  - /solver@stages.0: knn_pose
  - /solver@stages.1: lm
  - _self_

_target_: ikml.solvers.Pipeline
name: knn_pose_lm
stages:
  "0":
    hand_on: 8            # every candidate may seed LM ...
  "1":
    seeds_per_round: 1    # ... one at a time, best first
    seed_round_iters: 4
