# @package _global_
# SA: maximum temperature T_max (Figure 11), section III.A.
#   python -m ikml.eval solver=sa +sweep=sa_t_max
defaults:
  - _base/tuning
  - _self_

tuning:
  solver: sa
hydra:
  sweeper:
    params:
      solver.t_max: 1,10,50,100,200,500,1000,10000
