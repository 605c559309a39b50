# ffnn prediction refined by NR on all joints, restarts when the learned seed does not converge.
defaults:
  - /solver@stages.0: ffnn
  - /solver@stages.1: nr
  - _self_

_target_: ikml.solvers.Pipeline
name: nnnr
