# @package _global_
# SA: minimum temperature T_min (Figure 12), section III.A.
#   python -m ikml.eval solver=sa +sweep=sa_t_min
defaults:
  - _base/tuning
  - _self_

tuning:
  solver: sa
hydra:
  sweeper:
    params:
      solver.t_min: 1e-3,1e-7,1e-10,1e-20,1e-30,1e-40,1e-50,1e-60
