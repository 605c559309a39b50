"""Solvers: everything that maps targets (+ optional seeds) to joint configurations."""

from ikml.solvers.base import Pipeline, Solver, Stopwatch, check_seeds
from ikml.solvers.newton import LeastSquaresRefiner, LevenbergMarquardt, NewtonRaphson

__all__ = [
    "LeastSquaresRefiner",
    "LevenbergMarquardt",
    "NewtonRaphson",
    "Pipeline",
    "Solver",
    "Stopwatch",
    "check_seeds",
]
