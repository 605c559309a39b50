# Quantum-behaved PSO (Sun et al. 2004): β falls linearly 1.0 -> 0.5. The paper gives no tuned
# values; population 20 as its PSO, 300 iterations as its Table 5 count (302).
_target_: ikml.solvers.population.QPSO
name: qpso
pop_size: 20
max_iters: 300
beta_start: 1.0
beta_end: 0.5
dtype: float64
compact: true
