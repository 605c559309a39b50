# Genetic algorithm, the paper's Algorithm 2: population 30, mutation 1 % (section III.A.1).
# Real-coded with blend crossover and bit-scale mutation kicks (see ikml.solvers.population.GA);
# 200 generations at most (30 x 200 = 6,000 evaluations per target).
_target_: ikml.solvers.population.GA
name: ga
pop_size: 30
max_iters: 200
mutation_rate: 0.01
crossover_rate: 0.9
tournament_size: 3
blend_alpha: 0.5
bits: 25
dtype: float64
compact: true
