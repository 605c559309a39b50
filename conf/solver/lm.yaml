# Damped least squares, Chan-style damping λ = k·½‖e‖² (+ λ_min), random seeds + restarts.
_target_: ikml.solvers.newton.LevenbergMarquardt
name: lm
k: 0.1                 # [1/m²]
lambda_min: 1.0e-9
max_iters: 20          # per round
n_seeds: null          # random seeds per target when none are given; null: 1 on the kernel (torch: 8 for one target, 1 from 64 on)
retries: [4, 16, 64]   # seeds per target of each restart round on the still-unsolved targets; [] = single shot
refine_joints: null    # 0-based joint indices to move; null = all
rot_weight: 0.5        # residual metres per radian (full-pose targets)
dtype: float64
differentiable: false
compile: false         # torch path: fuse each iteration with torch.compile
backend: auto          # auto: the compiled kernel on CPU (torch on CUDA / differentiable) | kernel | torch
threads: null          # null: $IKML_NUM_THREADS, else 1 below 256 rows, else the physical cores
max_time_ms: null      # a time bound per call [ms] (a batch: the whole call); past it, the best so far
seeds_per_round: null  # given seeds (a hybrid's ranked hypotheses) this many at a time, best first; null: all at once
seed_round_iters: null # steps of each round of given seeds; null: max_iters
seed_round_contraction: 0.5 # past seed_round_iters, a round goes on (to max_iters) while each step shrinks its best score below 0.5x; 0: off
