# DTNR as the paper describes it: the Newton stage moves only joints 1-3 (0-based [0, 1, 2]); the
# wrist keeps the tree's prediction, restarts included.
defaults:
  - /solver@stages.0: tree
  - /solver@stages.1: nr
  - _self_

_target_: ikml.solvers.Pipeline
name: dtnr_paper
stages:
  "1":
    refine_joints: [0, 1, 2]
