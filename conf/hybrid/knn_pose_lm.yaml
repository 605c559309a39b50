# knn_pose's 8 nearest rows of a full pose, all refined by LM in full-pose mode (position +
# orientation residual) in lockstep: a target's round ends when the first converges; restarts when
# none does. Pose targets (B, 4, 4) only.
defaults:
  - /solver@stages.0: knn_pose
  - /solver@stages.1: lm
  - _self_

_target_: ikml.solvers.Pipeline
name: knn_pose_lm
stages:
  "0":
    hand_on: 8          # every candidate seeds LM, not only the best
