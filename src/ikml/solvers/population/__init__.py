"""Population metaheuristics batched over targets: SA, GA, DE, PSO, QPSO and AFSA.

`base` holds their common part (ask/tell on the search core); each family has its own module.
"""

from ikml.solvers.population.annealing import SA
from ikml.solvers.population.base import Bounds, PopulationSolver, reflect, take
from ikml.solvers.population.evolution import DE, GA
from ikml.solvers.population.fish import AFSA
from ikml.solvers.population.swarm import PSO, QPSO

__all__ = ["AFSA", "DE", "GA", "PSO", "QPSO", "SA", "Bounds", "PopulationSolver", "reflect", "take"]
