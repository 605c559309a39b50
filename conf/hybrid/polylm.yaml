# poly prediction refined by LM on all joints, restarts when the learned seed does not converge.
defaults:
  - /solver@stages.0: poly
  - /solver@stages.1: lm
  - _self_

_target_: ikml.solvers.Pipeline
name: polylm
