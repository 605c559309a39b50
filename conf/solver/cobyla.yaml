# COBYLA (scipy.optimize, bounded), one target at a time; n_workers > 1 runs targets in a process
# pool. 1,000 evaluations is scipy's default budget.
_target_: ikml.solvers.scipy_opt.COBYLA
name: cobyla
max_iters: 1000
rhobeg: 0.5
tol: 1.0e-8
n_starts: 1
stop_at_tol: true
n_workers: 1
