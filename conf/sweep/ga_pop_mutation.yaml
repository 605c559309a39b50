# @package _global_
# GA: population x mutation probability (Figures 9-10), section III.A.
#   python -m ikml.eval solver=ga +sweep=ga_pop_mutation
defaults:
  - _base/tuning
  - _self_

tuning:
  solver: ga
hydra:
  sweeper:
    params:
      solver.pop_size: range(10,101,10)
      solver.mutation_rate: 0.001,0.0025,0.005,0.01,0.02,0.05,0.1
