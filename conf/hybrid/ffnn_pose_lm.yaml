# ffnn_pose's hypotheses of a full pose (its 8 heads), all refined by LM in full-pose mode (position +
# orientation residual) in lockstep: a target's round ends when the first converges; restarts when
# none does. Pose targets (B, 4, 4) only. hybrid.stages.0.hand_on=1 refines the best-ranked head only.
defaults:
  - /solver@stages.0: ffnn_pose
  - /solver@stages.1: lm
  - _self_

_target_: ikml.solvers.Pipeline
name: ffnn_pose_lm
stages:
  "0":
    hand_on: 8          # every hypothesis seeds LM, not only the best
