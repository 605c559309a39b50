# DTNR refining joints 1-4 (0-based [0, 1, 2, 3]): the shoulder and the elbow. Joints 1-3 alone
# (dtnr_paper) cannot change the flange's distance from the shoulder -- all three axes meet
# there -- so they fix a tree seed only when its elbow is already right; adding the elbow is the
# smallest subset that can.
defaults:
  - /solver@stages.0: tree
  - /solver@stages.1: nr
  - _self_

_target_: ikml.solvers.Pipeline
name: dtnr4
stages:
  "1":
    refine_joints: [0, 1, 2, 3]
