# Geometric cyclic coordinate descent (Fig. 5): each joint to its best in-limits angle in closed
# form, flange to base; up to 300 sweeps (Table 5's count), one random start per target.
_target_: ikml.solvers.ccd.CCD
name: ccd
max_iters: 300
n_starts: 1
order: backward
dtype: float64
compact: true
