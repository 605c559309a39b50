# @package _global_
# DE: population size (Figures 10-11), section III.A.
#   python -m ikml.eval solver=de +sweep=de_pop
defaults:
  - _base/tuning
  - _self_

tuning:
  solver: de
hydra:
  sweeper:
    params:
      solver.pop_size: range(5,101,5)
