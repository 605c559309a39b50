# Particle swarm, the paper's Algorithm 3 (eq. 10-11), batched over targets.
# Population 20 as tuned in section III.A.4; w, c1, c2 are scikit-opt's defaults (what the paper ran);
# 150 iterations is scikit-opt's default budget (20 x 150 = 3,000 evaluations per target at most).
_target_: ikml.solvers.population.PSO
name: pso
pop_size: 20
max_iters: 150
w: 0.8
c1: 0.5
c2: 0.5
dtype: float64
compact: true
