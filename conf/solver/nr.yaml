# The paper's Newton-Raphson (eq. 9): q ← q + J⁺ e with the right pseudo-inverse, random seeds + restarts.
_target_: ikml.solvers.newton.NewtonRaphson
name: nr
eps: 1.0e-12           # Tikhonov floor on J Jᵀ, only for exact singularities
max_step_rad: null     # null = the paper's uncapped step
max_iters: 30          # the paper's iteration count
n_seeds: null          # null: 1 on the kernel (torch: 8 seeds for one target, 1 from 64 targets on)
retries: [4, 16, 64]
refine_joints: null
rot_weight: 0.5
dtype: float64
differentiable: false
compile: false         # torch path: fuse each iteration with torch.compile
backend: auto          # auto: the compiled kernel on CPU (torch on CUDA / differentiable) | kernel | torch
threads: null          # null: $IKML_NUM_THREADS, else 1 below 256 rows, else the physical cores
max_time_ms: null      # a time bound per call [ms] (a batch: the whole call); past it, the best so far
seeds_per_round: null  # given seeds (a hybrid's ranked hypotheses) this many at a time, best first; null: all at once
seed_round_iters: null # steps of each round of given seeds; null: max_iters
seed_round_contraction: 0.5 # past seed_round_iters, a round goes on (to max_iters) while each step shrinks its best score below 0.5x; 0: off
