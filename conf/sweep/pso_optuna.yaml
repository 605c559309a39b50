# @package _global_
# Automatic tuning with Optuna (needs the plugins: pip install -e '.[sweep]'), trials run in
# parallel on this machine by the joblib launcher:
#   python -m ikml.eval solver=pso +sweep=pso_optuna
# The objective is ikml.eval's return value, the success rate on the eval targets (maximised).
# Any solver: copy this file, set `solver` and the search space in hydra.sweeper.params.
# On a cluster swap the launcher: `hydra/launcher=submitit_slurm` (hydra-submitit-launcher) or
# `hydra/launcher=ray` (hydra-ray-launcher); the sweep itself does not change.
defaults:
  - override /hydra/sweeper: optuna
  - override /hydra/launcher: joblib

tuning:
  solver: pso
eval:
  batch: true
hydra:
  mode: MULTIRUN
  sweeper:
    direction: maximize
    n_trials: 20
    n_jobs: 2
    sampler:
      seed: 0
    params:
      solver.pop_size: int(interval(5, 100))
      solver.w: interval(0.2, 1.0)
      solver.c1: interval(0.1, 2.0)
      solver.c2: interval(0.1, 2.0)
  launcher:
    n_jobs: 2
