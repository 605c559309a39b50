# @package _global_
# What every section III.A tuning sweep (conf/sweep/<method>_<parameter>.yaml) shares: a multirun
# in which every node runs 5 times (eval.solve_seed 1-5: new populations, the same eval targets),
# each run solving all targets in one batched call (eval.batch) and recording time and fitness in
# its metrics.json. `python -m ikml.report` aggregates the runs of a node by the paper's rule
# (stated once, in ikml.report.tuning_table) and draws time in green, fitness in blue.
# A sweep sets `tuning.solver` and its grid in hydra.sweeper.params; the swept keys are keys of the
# `solver` node, so it composes with any primary config that holds one solver at `solver`
# (conf/eval.yaml; the tests also compose it against conf/solve.yaml).
eval:
  batch: true
  solve_seed: 1
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      eval.solve_seed: range(1,6)
