# Simulated annealing, the paper's Algorithm 1 with scikit-opt's fast schedule and Table 2's tuned
# T_max 100, T_min 1e-50, max stay counter 20. 20 chains x 15 moves = 300 evaluations per
# temperature level (scikit-opt's L); T_min ends the run after 326 levels (Table 5 counts 321).
_target_: ikml.solvers.population.SA
name: sa
pop_size: 20
chain_length: 15
max_iters: 400
t_max: 100.0
t_min: 1.0e-50
max_stay_counter: 20
m: 1.0
n: 1.0
quench: 1.0
dtype: float64
compact: true
