# @package _global_
# AFSA: maximum attempts (MAS) (Figure 18), section III.A.
#   python -m ikml.eval solver=afsa +sweep=afsa_mas
defaults:
  - _base/tuning
  - _self_

tuning:
  solver: afsa
hydra:
  sweeper:
    params:
      solver.max_try_num: 1,2,3,4,5,10,20,50,100
