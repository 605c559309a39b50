# @package _global_
# SA: max stay counter (Figure 13), section III.A.
#   python -m ikml.eval solver=sa +sweep=sa_stay
defaults:
  - _base/tuning
  - _self_

tuning:
  solver: sa
hydra:
  sweeper:
    params:
      solver.max_stay_counter: 5,10,15,20,30,50,100,150
