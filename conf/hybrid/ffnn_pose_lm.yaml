# ffnn_pose's hypotheses of a full pose (its 8 heads), ranked by FK pose error; the best two refined
# by LM in full-pose mode (position + orientation residual) in lockstep: a target's round ends when
# the first converges; restarts when none does. Pose targets (B, 4, 4) only. The compiled loop pays
# for every seed in lockstep, so two beat eight on time (fewer iterations, 8x the cost of each):
# hybrid.stages.0.hand_on=8 refines every head, =1 the best one only.
defaults:
  - /solver@stages.0: ffnn_pose
  - /solver@stages.1: lm
  - _self_

_target_: ikml.solvers.Pipeline
name: ffnn_pose_lm
stages:
  "0":
    hand_on: 2          # the two best-ranked heads seed LM in lockstep
