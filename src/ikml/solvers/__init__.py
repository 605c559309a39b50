"""Solvers: everything that maps targets (+ optional seeds) to joint configurations."""

from ikml.solvers.base import Pipeline, Solver, Stopwatch, check_seeds

__all__ = ["Pipeline", "Solver", "Stopwatch", "check_seeds"]
