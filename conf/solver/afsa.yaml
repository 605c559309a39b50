# Artificial fish swarm (prey / swarm / follow), Table 3's tuned values: population 1, q 0.971,
# max attempts (MAS) 4, visual range 0.6. With one fish only preying is left (the paper's 47 %
# success); pop_size=10 or more brings the swarm back. step and delta are scikit-opt's defaults;
# 300 iterations is its default budget (13 evaluations per fish per iteration).
_target_: ikml.solvers.population.AFSA
name: afsa
pop_size: 1
max_iters: 300
max_try_num: 4
step: 0.5
visual: 0.6
q: 0.971
delta: 0.5
dtype: float64
compact: true
