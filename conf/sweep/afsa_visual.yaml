# @package _global_
# AFSA: visual range (Figure 19), section III.A.
#   python -m ikml.eval solver=afsa +sweep=afsa_visual
defaults:
  - _base/tuning
  - _self_

tuning:
  solver: afsa
hydra:
  sweeper:
    params:
      solver.visual: 0.1,0.2,0.3,0.4,0.5,0.6,0.8,1.0,1.5
