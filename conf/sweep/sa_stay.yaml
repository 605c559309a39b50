# @package _global_
# SA: max stay counter (Figure 13): the section III.A tuning.
#   python -m ikml.eval solver=sa +sweep=sa_stay      (a multirun: hydra.mode below)
# Every node runs 5 times (eval.solve_seed 1-5: new populations, the same eval targets) and
# records time and best fitness in its metrics.json; the tuning report takes per node the best
# fitness of the 5 runs and the mean time of the best 2 (the paper's rule) and draws time in
# green, fitness in blue. Nodes solve all targets in one batched call (eval.batch). The swept
# keys are keys of the `solver` node, so this composes with any primary config that holds one
# solver at `solver` (conf/eval.yaml; the tests also compose it against conf/solve.yaml).
tuning:
  solver: sa
  runs_per_node: 5
  aggregate: {fitness: best_of_runs, time: mean_of_best_2}
eval:
  batch: true
  solve_seed: 1
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      solver.max_stay_counter: 5,10,15,20,30,50,100,150
      eval.solve_seed: range(1,6)
