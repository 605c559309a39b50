# @package _global_
# PSO: population size (Figure 15), section III.A.
#   python -m ikml.eval solver=pso +sweep=pso_pop
defaults:
  - _base/tuning
  - _self_

tuning:
  solver: pso
hydra:
  sweeper:
    params:
      solver.pop_size: range(5,101,5)
