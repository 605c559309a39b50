# @package _global_
# AFSA: visual decay q (the paper's exploration factor) (Figure 17), section III.A.
#   python -m ikml.eval solver=afsa +sweep=afsa_q
defaults:
  - _base/tuning
  - _self_

tuning:
  solver: afsa
hydra:
  sweeper:
    params:
      solver.q: 0.9,0.93,0.95,0.96,0.971,0.98,0.99,1.0
