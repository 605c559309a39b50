# The paper's DTNR: decision-tree prediction refined by Newton-Raphson, here on all 7 joints,
# with the engine's restarts when the learned seed does not converge (stages.1.retries=[] = single shot).
defaults:
  - /solver@stages.0: tree
  - /solver@stages.1: nr
  - _self_

_target_: ikml.solvers.Pipeline
name: dtnr
