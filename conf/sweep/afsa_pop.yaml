# @package _global_
# AFSA: population size (Figure 16), section III.A.
#   python -m ikml.eval solver=afsa +sweep=afsa_pop
defaults:
  - _base/tuning
  - _self_

tuning:
  solver: afsa
hydra:
  sweeper:
    params:
      solver.pop_size: 1,2,5,10,15,20,30,50
