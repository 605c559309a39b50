# Differential evolution, population 20 (section III.A.2). scipy's defaults otherwise (best1bin,
# F dithered in [0.5, 1), CR 0.7), synchronous updates. The paper's "mutation probability 0.1 %" has
# no counterpart in DE/best/1/bin and is not used. 200 generations (4,000 evaluations per target).
_target_: ikml.solvers.population.DE
name: de
pop_size: 20
max_iters: 200
strategy: best1bin
mutation: [0.5, 1.0]
recombination: 0.7
dtype: float64
compact: true
