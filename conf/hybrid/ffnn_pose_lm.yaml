# ffnn_pose prediction of a full pose refined by LM in full-pose mode (position + orientation residual),
# restarts when the learned seed does not converge. Pose targets (B, 4, 4) only.
defaults:
  - /solver@stages.0: ffnn_pose
  - /solver@stages.1: lm
  - _self_

_target_: ikml.solvers.Pipeline
name: ffnn_pose_lm
