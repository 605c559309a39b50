"""Solvers: everything that maps targets (+ optional seeds) to joint configurations."""

from ikml.solvers.base import Pipeline, Solver, Stopwatch, check_seeds
from ikml.solvers.ccd import CCD
from ikml.solvers.newton import LeastSquaresRefiner, LevenbergMarquardt, NewtonRaphson
from ikml.solvers.population import AFSA, DE, GA, PSO, QPSO, SA, PopulationSolver
from ikml.solvers.predictor import PredictorSolver
from ikml.solvers.scipy_opt import COBYLA, NelderMead

__all__ = [
    "AFSA",
    "CCD",
    "COBYLA",
    "DE",
    "GA",
    "PSO",
    "QPSO",
    "SA",
    "LeastSquaresRefiner",
    "LevenbergMarquardt",
    "NelderMead",
    "NewtonRaphson",
    "Pipeline",
    "PopulationSolver",
    "PredictorSolver",
    "Solver",
    "Stopwatch",
    "check_seeds",
]
