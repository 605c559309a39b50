# Nelder-Mead (scipy.optimize, bounded), one target at a time; n_workers > 1 runs targets in a
# process pool. 1,400 iterations is scipy's default for 7 variables (200 n).
_target_: ikml.solvers.scipy_opt.NelderMead
name: nm
max_iters: 1400
adaptive: false
xatol: 1.0e-8
fatol: 1.0e-8
n_starts: 1
stop_at_tol: true
n_workers: 1
